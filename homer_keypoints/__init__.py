"""The pointing pipeline: a prompt and calibrated RGB-D frames in, the pixels a backend names and
their 3D points in the world frame out (``parsing``, ``backends``, ``backproject``, ``locate``)."""
