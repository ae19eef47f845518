"""Robot-side client of the HoMeR services: the gRPC contracts (``homer_client.v1``), the shared
vocabulary, the wire conversions, the channel and health check, and the WBC, keypoint and policy
clients. Needs numpy, grpcio and protobuf only; png and jpeg images also need pillow (the
``images`` extra: ``pip install homer-client[images]``)."""

__version__ = "0.2.0"
