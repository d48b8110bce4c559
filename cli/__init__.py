"""The `bivo` command (installed as `bivo.cli`)."""
