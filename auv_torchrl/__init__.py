"""auv-torchrl: El-Fakdi's policy-gradient behaviour learning for underwater robots, on TorchRL."""

__version__ = "0.1.0"
