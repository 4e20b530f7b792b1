"""Configuration: the model dataclass, the sections shared by training and inference, YAML I/O, the shipped
presets."""
