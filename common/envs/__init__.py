"""Goal-conditioned environments behind one interface, and the registry of their names."""
