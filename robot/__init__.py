"""pickcell robot side: robot agent, ur_rtde driver, mock UR controller."""
