"""pickcell vision agent: frame sources, colour/ArUco detection, pose, filter, Zenoh publishing."""
