"""The gRPC servers (WBC, keypoints, policy), their launcher and their Docker images."""
