"""The whole-body controller as a gRPC service (``homer.v1.WholeBodyController``) and ``homer wbc serve``."""
