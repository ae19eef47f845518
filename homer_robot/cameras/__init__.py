"""The robot's cameras behind one interface (``Camera.read() -> CameraFrame``): RealSense, RTSP, recorded."""
