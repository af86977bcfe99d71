"""Motion cueing: each physics frame's vehicle state becomes a platform pose command."""
