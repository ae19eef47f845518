"""The policy service (``homer.v1.PolicyService``): HoMeR's keypose and dense sub-policies behind one
session-based API; ``sessions``, ``requests`` (decoding and checks), ``batching``, ``server``, ``cli``.
"""
