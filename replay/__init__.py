"""bher.replay."""
