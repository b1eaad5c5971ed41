"""The road network as the planners, the expert, the metrics and the sources read it: lanes,
their topology and widths (`lanes.LaneNetwork`), and chains of consecutive lanes (`chains`)."""
