"""A mock UR e-Series controller at the wire: the real ur_rtde client drives it (`pickcell mock-ur`)."""
