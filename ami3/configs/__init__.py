"""Default TOML configurations shipped with ami3."""
