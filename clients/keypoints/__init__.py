"""Client programs for the keypoint service: ``homer keypoints locate`` and ``annotate``, and its benchmark."""
