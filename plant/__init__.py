"""plant: robot description, eq. 5 model, DC motors, PID and the simulator of the wheels."""
