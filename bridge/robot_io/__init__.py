"""A real robot's link: the serial frames, the host-side bridge and the firmware emulator."""
