"""Frame sources behind one interface (`FrameSource`): OpenCV camera, image folder, synthetic camera."""
