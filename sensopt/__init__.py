"""sensopt: certify, or refute with a witness, a steering network over a disturbance family."""

__version__ = "0.1.0"
