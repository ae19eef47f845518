"""The policy service (``homer.v1.PolicyService``): HoMeR's keypose and dense sub-policies
behind one session-based API.

Modules: ``sessions`` (per-episode state and the LRU store), ``requests`` (request decoding,
size limits and range checks), ``batching`` (concurrent requests of one kind in one forward
pass), ``server`` (the gRPC servicer) and ``cli`` (``homer policy serve``). The robot-side
client is ``homer_client.policy``.
"""
