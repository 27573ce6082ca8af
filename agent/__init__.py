"""cbfmix.agent: one robot's process (node logic without I/O, plus the Zenoh wiring)."""
