"""bher.learner."""
