"""Robot-side client of the HoMeR services: the gRPC contracts (``v1``), the shared vocabulary, wire
conversions, channel and health check, and the WBC, keypoint and policy clients. Needs numpy, grpcio
and protobuf; png and jpeg images also pillow (``pip install homer-client[images]``).
"""

__version__ = "0.3.0"
