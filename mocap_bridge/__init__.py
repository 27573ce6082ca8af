"""cbfmix.mocap_bridge: pose sources (the simulator now, Qualisys QTM in the lab) -> pose keys."""
