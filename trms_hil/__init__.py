"""trms-hil: hardware-in-the-loop service for the twin rotor MIMO system."""

__version__ = "0.1.0"
