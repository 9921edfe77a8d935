"""Hardware behind one interface: the simulated box now, a real DAQ later."""
