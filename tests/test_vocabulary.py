"""homer_client.vocabulary: the mode labels trained models and datasets depend on, mode parsing,
the proprioception layout, the observation keys against what the simulator returns, and that
the module needs numpy only."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from homer_client.vocabulary import (
    CONTROL_MODE_NAMES,
    NUM_POLICY_MODES,
    POLICY_MODE_NAMES,
    PROPRIO_DIM,
    PROPRIO_EE_POSE_WORLD,
    PROPRIO_EE_POSITION_WORLD,
    PROPRIO_EE_QUATERNION_WORLD,
    PROPRIO_GRIPPER_OPENING,
    PROPRIO_NAMES,
    ControlMode,
    Observation,
    ObsKey,
    PolicyMode,
    num_policy_modes,
    proprio_from_obs,
)


def test_policy_mode_labels_keep_the_order_checkpoints_and_datasets_were_made_with() -> None:
    assert [(mode.value, mode.label) for mode in PolicyMode] == [
        ("keypose", 0),
        ("dense", 1),
        ("terminate", 2),
        ("base_keypose", 3),
    ]
    assert POLICY_MODE_NAMES == ("keypose", "dense", "terminate", "base_keypose") and NUM_POLICY_MODES == 4
    assert [PolicyMode.from_label(np.int64(i)) for i in range(4)] == list(PolicyMode)
    # whole-body checkpoints' mode heads have the first three classes, decoupled (base + arm) ones all four
    assert num_policy_modes("whole_body") == 3 and num_policy_modes("base_arm") == 4
    with pytest.raises(ValueError, match="control must be one of"):
        num_policy_modes("wheels")
    assert PolicyMode.DENSE == "dense" and f"{PolicyMode.TERMINATE}" == "terminate"  # plain strings where read


def test_policy_modes_parse_from_names_and_labels_and_refuse_anything_else() -> None:
    assert PolicyMode.parse("dense") is PolicyMode.DENSE
    assert PolicyMode.parse(np.int8(0)) is PolicyMode.KEYPOSE
    assert PolicyMode.parse(PolicyMode.TERMINATE) is PolicyMode.TERMINATE
    with pytest.raises(
        ValueError, match=r"unknown mode 'sprint'; expected one of \['keypose', 'dense', 'terminate', 'base_keypose'\]"
    ):
        PolicyMode.parse("sprint")
    with pytest.raises(ValueError, match="mode index 4 out of range"):
        PolicyMode.parse(4)
    with pytest.raises(ValueError, match="mode index -1 out of range"):
        PolicyMode.from_label(-1)


def test_control_modes() -> None:
    assert CONTROL_MODE_NAMES == ("whole_body", "arm_only")
    assert ControlMode.parse("arm_only") is ControlMode.ARM_ONLY
    with pytest.raises(
        ValueError, match=r"action\['wbc_mode'\] must be one of \['whole_body', 'arm_only'\], got 'legs'"
    ):
        ControlMode.parse("legs", "action['wbc_mode']")
    with pytest.raises(ValueError, match="must be one of"):
        ControlMode.parse(1)  # type: ignore[arg-type]


def test_the_proprioception_layout_covers_the_vector_once() -> None:
    assert PROPRIO_DIM == len(PROPRIO_NAMES) == 8
    covered = np.zeros(PROPRIO_DIM, int)
    for part in (PROPRIO_EE_POSITION_WORLD, PROPRIO_EE_QUATERNION_WORLD, PROPRIO_GRIPPER_OPENING):
        covered[part] += 1
    assert covered.tolist() == [1] * PROPRIO_DIM
    assert PROPRIO_EE_POSE_WORLD == slice(PROPRIO_EE_POSITION_WORLD.start, PROPRIO_EE_QUATERNION_WORLD.stop)
    assert PROPRIO_NAMES[PROPRIO_GRIPPER_OPENING] == ObsKey.GRIPPER_OPENING


def test_proprio_from_obs_rounds_to_float32_once() -> None:
    pose = np.array([0.1, -0.2, 0.30000001, 0.7071067811865476, 0.0, 0.7071067811865475, 1e-9])
    vector = proprio_from_obs({ObsKey.EE_POSE_WORLD: pose, ObsKey.GRIPPER_OPENING: 0.25})
    assert vector.dtype == np.float32 and vector.shape == (PROPRIO_DIM,)
    np.testing.assert_array_equal(vector, np.concatenate([pose, [0.25]]).astype(np.float32))


def test_observation_keys_are_the_typed_observations() -> None:
    constants = {value for name, value in vars(ObsKey).items() if not name.startswith("_")}
    assert constants == set(Observation.__required_keys__) | set(Observation.__optional_keys__)


def test_the_simulator_returns_the_typed_observation() -> None:
    from homer.clients.sim.env import EnvConfig, HomerEnv

    with HomerEnv("cube", EnvConfig(render=False)) as env:
        obs = env.reset(seed=0)
    assert set(obs) == set(Observation.__required_keys__)
    assert np.shape(obs[ObsKey.EE_POSE_WORLD]) == (7,) and np.shape(obs[ObsKey.BASE_POSE]) == (3,)


def test_the_vocabulary_needs_numpy_only() -> None:
    code = (
        "import sys, homer_client.vocabulary\n"
        "heavy = sorted(m for m in ('grpc', 'google.protobuf', 'torch', 'mujoco', 'PIL') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"homer_client.vocabulary pulled in {result.stdout.strip()}"
