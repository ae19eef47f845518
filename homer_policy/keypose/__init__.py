"""HoMeR's keypose policy: a Transformer over the point cloud predicting a salient point, the
end-effector target (via per-point offsets), orientation, gripper and the next mode.
"""
