"""The ego's bird's-eye view: the frame that maps metres to pixels (`frame.BevFrame`), the
rasterizer that draws a scene into channels, and the ground-truth heatmaps built in that frame."""
