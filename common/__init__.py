"""bher.common."""
