"""Studies: the study files (TOML) of the built-in world, the synthetic stand-in and model
sweeps, read and built."""
