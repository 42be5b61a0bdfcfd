"""featherfall: controllable motion synthesis of lightweight objects in air."""
__version__ = "0.1.0"
