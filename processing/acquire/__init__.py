"""From photos to measured slices: camera calibration, board poses, spheres and the flash, gray
cards, rectification, the average BRDF, and the process pipeline that runs them."""
