"""The simulated plant: actuators, specimen, transducers (DESIGN §5)."""
