"""The keypoint server: ``homer_keypoints.locate`` behind ``homer.v1.KeypointService``."""
