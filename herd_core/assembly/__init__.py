"""The combined ADROIT-hand + target-robot model: robot specs, placement, and (later) the assembly."""
