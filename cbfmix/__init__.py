"""cbfmix: a control-barrier-function mixer for safe human-in-the-loop multi-robot control."""

__version__ = "0.1.0"
