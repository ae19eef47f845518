"""How long a person's work takes the tool: 20 scripted demonstrations annotated through the session
API as a person would (open, check the defaults, one click per keypose, save each episode, open again).

The 20 episodes are copies of 2 collected demonstrations (collecting 20 takes about a minute here),
listed under their own names: the tool's work per episode does not depend on which scene it shows.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import zarr
from homer.clients.annotate.session import AnnotationSession
from homer.clients.sim.collect import CollectConfig, collect
from zarr.storage import LocalStore

from homer_policy.data.readers import KeyposeSamples
from homer_policy.data.store import open_dataset

EPISODES = 20


def twenty_demonstrations(path: Path) -> Path:
    """A dataset of ``EPISODES`` scripted demonstrations: 2 collected, the rest copies of them."""
    assert collect(CollectConfig(task="cube", out=path, episodes=2, image_size=32, num_points=256)) == 0
    names = list(open_dataset(path).episodes)
    for i in range(len(names), EPISODES):
        name = f"ep_{i:06d}"
        shutil.copytree(path / "episodes" / names[i % 2], path / "episodes" / name)
        names.append(name)
    zarr.open_group(LocalStore(path), mode="r+").attrs.update({"episodes": names})
    return path


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return twenty_demonstrations(tmp_path_factory.mktemp("twenty") / "cube")


def test_annotating_twenty_scripted_demonstrations(demos, capsys) -> None:
    start = time.perf_counter()
    session = AnnotationSession(demos)
    assert (
        session.progress().text() == f"{EPISODES} of {EPISODES} episodes left, {EPISODES} of {EPISODES} keyposes left"
    )
    clicks = 0
    for _ in range(EPISODES):
        for k, keypose in enumerate(session.keyposes):
            session.select_keypose(k)  # the person looks at the cloud and clicks the object once
            cloud = session.keypose_cloud()
            point = np.asarray(keypose.salient_point_world)
            origin = point + [0.0, 0.0, 0.8]
            session.click_ray(origin, point - origin)
            clicks += 1
        session.camera_views()  # what the person sees before saving
        session.timeline()
        assert session.save() == 1
        session.next_episode()
    elapsed = time.perf_counter() - start
    progress = AnnotationSession(demos).progress()  # opened again: nothing left
    assert progress.episodes_left == 0 and progress.keyposes_left == 0
    assert len(KeyposeSamples(demos)) > 0 and cloud.shape == (256, 6)
    with capsys.disabled():
        print(f"\nannotated {EPISODES} scripted demonstrations ({clicks} clicks) in {elapsed:.2f} s of tool time")
