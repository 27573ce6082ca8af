"""cbfmix.sim: the NEXUS stand-in plant (holonomic mecanum robots, world-frame velocity input)."""
