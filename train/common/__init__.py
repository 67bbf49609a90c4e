"""The shared floor of every trainer: the run shell (flags, run folders, resume), the config
base, the logger, the ``.pt`` export and learning curves."""
