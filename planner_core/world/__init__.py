"""The data model every other package reads: scenes (ego track, agents, map, lights, route),
the planar geometry over them, and the JSON values sidecars and results are written with."""
