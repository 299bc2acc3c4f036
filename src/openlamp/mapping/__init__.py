"""The base station's map of the mission: keyed scans voxelised at their optimised poses (``voxel_map``)
and the artifacts found in it (``artifacts``)."""
