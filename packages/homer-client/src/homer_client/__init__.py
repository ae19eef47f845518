"""Robot-side client of the HoMeR services: the gRPC contracts (``homer_client.v1``), the wire
conversions, the channel, and the WBC, keypoint and policy clients. Needs numpy, grpcio and
protobuf only."""

__version__ = "0.2.0"
