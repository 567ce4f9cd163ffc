"""The vision agent: camera sources, detection, geometry, the ArUco workspace, the temporal filter,
the pipeline, calibration and the vision node. It never imports `robot` nor the cell tooling."""
