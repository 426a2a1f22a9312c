"""Learned refinement of the MVS DSM: a network trained on synthetic cities corrects the
binned fused cloud (roofs matched at the ground's height, fattening beside walls, holes)
before the geometry stage fits its surface to it.
"""
