"""Configuration: model and loss dataclasses, the sections shared by training and inference, YAML I/O,
the shipped presets."""
