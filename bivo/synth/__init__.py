"""Synthetic nuScenes-format data: maps, scenarios, tables (`bivo synth`)."""
