"""The simulator: worlds, robots and sensors with ground truth (issue 3, in progress)."""
