"""bher.actor."""
