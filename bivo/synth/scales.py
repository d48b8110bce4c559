"""The map scales of `bivo synth --map-scale` (a module of its own: the command line reads them
without loading the map code)."""

#: "small" (one arterial, six sites) or "real" (a street grid of the real map's size).
MAP_SCALES = ("small", "real")
DEFAULT_MAP_SCALE = "small"  # SynthConfig.map_scale's default (and so bivo synth's)
