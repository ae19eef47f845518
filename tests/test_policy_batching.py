"""Batched inference: the :class:`Batcher` itself (grouping, order, limits, errors), the
policies' ``predict_batch`` against ``predict``, and real servers: a session's answers with
other sessions' requests in the same batch equal its answers from a ``max_batch = 1`` server.

Batched float reductions may differ from one-at-a-time ones in the last bits, and by how much
depends on the CPU, so answers are compared to a tolerance (1e-4: the differences are ~1e-7);
modes are compared exactly because the tiny models' mode heads decide by a wide margin
(:mod:`homer_policy.tiny`), and keypose requests are chosen so that their top-k saliency has a
clear gap (a near-tie could otherwise pick another point on one CPU)."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from homer.clients.bench.loadtest import measure_concurrent
from homer.services.policy.batching import Batcher, RecentSources
from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server
from homer.services.server import build_server
from homer_client.policy import PolicyClient

from homer_policy.checkpoint import load_policy
from tests.policy_observations import clear_keypose_obs, make_obs
from tests.policy_observations import proprio as proprio_of
from tests.tiny_policies import CAMERAS, save_tiny_policies

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[1]
ATOL = 1e-4


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> pathlib.Path:
    return save_tiny_policies(tmp_path_factory.mktemp("policy"))


@pytest.fixture(scope="module")
def local(checkpoints):
    return load_policy(checkpoints / "keypose"), load_policy(checkpoints / "dense")


def _run_concurrently(calls: list) -> list:
    """The results of ``calls`` started together on threads (errors re-raised)."""
    results: list = [None] * len(calls)
    errors: list[BaseException] = []
    start = threading.Barrier(len(calls))

    def worker(index: int) -> None:
        try:
            start.wait(timeout=30)
            results[index] = calls[index]()
        except BaseException as exc:  # re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(calls))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors, errors
    return results


# --------------------------------------------------------------------------- the batcher


def test_batcher_groups_concurrent_items_by_key_in_arrival_order() -> None:
    runs: list[list] = []

    def run(items):
        runs.append(list(items))
        return [item * 10 for item in items]

    batcher = Batcher("test", run, max_batch=4, wait_s=5.0)  # closes when full, long before 5 s
    try:
        items = [(1, "a"), (2, "b"), (3, "a"), (4, "a")]
        results = _run_concurrently([lambda i=i, k=k: batcher.submit(i, k) for i, k in items])
        assert [r.value for r in results] == [10, 20, 30, 40]
        assert sorted(len(run) for run in runs) == [1, 3]
        assert sorted(map(sorted, runs)) == [[1, 3, 4], [2]]
        assert {r.value: r.batch_size for r in results} == {10: 3, 20: 1, 30: 3, 40: 3}
        assert batcher.batch_sizes() == {3: 1, 1: 1}
    finally:
        batcher.close()


def test_max_batch_one_runs_items_alone_and_a_lone_item_runs_after_wait_s() -> None:
    one = Batcher("one", lambda items: [len(items)] * len(items), max_batch=1, wait_s=5.0)
    try:
        results = _run_concurrently([lambda: one.submit("x")] * 4)
        assert [r.batch_size for r in results] == [1] * 4 and one.batch_sizes() == {1: 4}
    finally:
        one.close()
    waiting = Batcher("wait", lambda items: list(items), max_batch=8, wait_s=0.05)
    try:
        started = time.monotonic()
        assert waiting.submit("alone").batch_size == 1
        assert 0.04 <= time.monotonic() - started < 5.0
    finally:
        waiting.close()
    with pytest.raises(ValueError, match="max_batch"):
        Batcher("bad", list, max_batch=0)


def test_the_wait_ends_once_every_recently_active_source_has_a_request_waiting() -> None:
    recent = RecentSources(window_s=60.0)
    batcher = Batcher("test", lambda items: list(items), max_batch=8, wait_s=5.0, expected=recent.active)
    try:
        recent.touch("robot-a")
        started = time.monotonic()
        assert batcher.submit("alone", source="robot-a").batch_size == 1
        assert time.monotonic() - started < 2.5  # not the 5 s wait: nobody else is expected
        for name in ("robot-a", "robot-b", "robot-c"):
            recent.touch(name)
        results = _run_concurrently(
            [lambda n=n: batcher.submit(n, source=n) for n in ("robot-a", "robot-b", "robot-c")]
        )
        assert [r.batch_size for r in results] == [3, 3, 3]  # waited for b and c, then ran at once
    finally:
        batcher.close()
    fading = RecentSources(window_s=0.05)
    fading.touch("gone")
    time.sleep(0.1)
    assert fading.active() == set()


def test_a_failing_batch_fails_its_requests_and_the_worker_goes_on() -> None:
    def run(items):
        if "bad" in items:
            raise ValueError("bad input")
        return list(items)

    batcher = Batcher("test", run, max_batch=2, wait_s=5.0)
    try:
        with pytest.raises(ValueError, match="bad input"):  # alone: its own error
            batcher.submit("bad")
        outcomes = _run_concurrently([lambda: _outcome(batcher, "bad"), lambda: _outcome(batcher, "good")])
        for outcome in outcomes:  # together: a server fault, the other request's text not shown
            assert (
                isinstance(outcome, RuntimeError) and "batch of 2" in str(outcome) and "bad input" not in str(outcome)
            )
        assert batcher.submit("fine").value == "fine"
    finally:
        batcher.close()
    with pytest.raises(RuntimeError, match="closed"):
        batcher.submit("late")


def _outcome(batcher: Batcher, item: str) -> object:
    try:
        return batcher.submit(item).value
    except Exception as exc:  # the outcome is the exception
        return exc


# --------------------------------------------------------------------------- the policies in-process


def test_keypose_predict_batch_equals_predict_per_request(local) -> None:
    keypose, _ = local
    requests = [clear_keypose_obs(keypose, 100 * i, salient=i % 2 == 1) for i in range(4)]
    clouds = [obs["point_cloud"] for obs, _ in requests]
    proprios = [proprio_of(obs) for obs, _ in requests]
    points = [point for _, point in requests]
    batched = keypose.predict_batch(clouds, proprios, points)
    for prediction, cloud, proprio, point in zip(batched, clouds, proprios, points):
        alone = keypose.predict(cloud, proprio, point)
        np.testing.assert_allclose(prediction.position, alone.position, rtol=0, atol=ATOL)
        np.testing.assert_allclose(prediction.quaternion, alone.quaternion, rtol=0, atol=ATOL)
        np.testing.assert_allclose(prediction.saliency, alone.saliency, rtol=0, atol=ATOL)
        assert abs(prediction.gripper - alone.gripper) <= ATOL and prediction.next_mode == alone.next_mode
    with pytest.raises(ValueError, match="different numbers of points"):
        keypose.predict_batch([clouds[0], clouds[0][:10]], proprios[:2])


def test_dense_predict_batch_draws_each_element_from_its_own_generator(local) -> None:
    _, dense = local
    observations = [make_obs(200 + i) for i in range(3)]
    images = [np.stack([obs["rgb"][cam] for cam in CAMERAS]) for obs in observations]
    proprios = [proprio_of(obs) for obs in observations]
    alone = [dense.predict(i, p, dense.make_generator(seed)) for seed, (i, p) in enumerate(zip(images, proprios))]
    generators = [dense.make_generator(seed) for seed in range(3)]
    batched = dense.predict_batch(images, proprios, generators)
    # element 0 again, now next to other batch-mates, from a generator in the same state
    regenerated = [dense.make_generator(0), dense.make_generator(7)]
    swapped = dense.predict_batch([images[0], images[2]], [proprios[0], proprios[2]], regenerated)
    for got, want in [*zip(batched, alone), (swapped[0], alone[0])]:
        np.testing.assert_allclose(got.actions, want.actions, rtol=0, atol=ATOL)
        np.testing.assert_array_equal(got.modes, want.modes)
    # each generator advanced by exactly one draw: the next chunk matches the next one alone
    follow = dense.make_generator(1)
    dense.predict(images[1], proprios[1], follow)
    np.testing.assert_array_equal(
        dense.predict(images[0], proprios[0], generators[1]).actions,
        dense.predict(images[0], proprios[0], follow).actions,
    )
    with pytest.raises(ValueError, match="different sizes"):
        dense.predict_batch([images[0], images[0][:, :20]], proprios[:2], generators[:2])


# --------------------------------------------------------------------------- real servers


def _serve(checkpoints: pathlib.Path, max_batch: int, wait_s: float):
    servicer = PolicyServicer(
        load_policy(checkpoints / "keypose"),
        load_policy(checkpoints / "dense"),
        max_batch=max_batch,
        batch_wait_s=wait_s,
    )
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    return servicer, running


def test_a_sessions_answers_do_not_depend_on_its_batch_mates(checkpoints, local) -> None:
    """Four sessions act together on a batching server (keypose clouds of 200, 300 and 40
    points -- the first two reduce to the model's 64 -- and dense frames of two sizes), two
    rounds; each session's answers equal those of the same session alone on a max_batch = 1
    server (to float rounding; on the max_batch = 1 server acting together, bit for bit)."""
    keypose, _ = local
    sizes = (200, 300, 200, 40)
    requests = [clear_keypose_obs(keypose, 300 + 100 * i, salient=i % 2 == 0, points=n) for i, n in enumerate(sizes)]
    frames = [None, None, (36, 36), (36, 36)]  # None: make_obs's 40x48 frames
    for (obs, _), hw in zip(requests, frames):
        if hw is not None:
            obs["rgb"] = {cam: image[: hw[0], : hw[1]].copy() for cam, image in obs["rgb"].items()}

    def session(address: str, index: int):
        obs, point = requests[index]
        client = PolicyClient(address, timeout_s=60.0)
        client.reset(seed=index)
        return client, obs, point

    def rounds(servicer_address: str, together: bool) -> list[list]:
        clients = [session(servicer_address, i) for i in range(len(requests))]
        answers: list[list] = [[] for _ in clients]
        try:
            for _ in range(2):
                for kind in ("keypose", "dense"):
                    calls = [
                        (lambda c=c, o=o, p=p: c.act_keypose(o, p))
                        if kind == "keypose"
                        else (lambda c=c, o=o: c.act_dense(o))
                        for c, o, p in clients
                    ]
                    results = _run_concurrently(calls) if together else [call() for call in calls]
                    for answer, result in zip(answers, results):
                        answer.append(result)
        finally:
            for client, _, _ in clients:
                client.close()
        return answers

    one_servicer, one = _serve(checkpoints, max_batch=1, wait_s=0.0)
    batch_servicer, batching = _serve(checkpoints, max_batch=4, wait_s=5.0)  # a batch closes when 4 wait
    try:
        alone = rounds(one.address, together=False)
        one_at_a_time = rounds(one.address, together=True)
        together = rounds(batching.address, together=True)
        assert set(one_servicer.batchers["keypose"].batch_sizes()) == {1}
        # keypose: 64-point clouds together, the 40-point one alone; dense: by frame size
        assert batch_servicer.batchers["keypose"].batch_sizes() == {3: 2, 1: 2}
        assert batch_servicer.batchers["dense"].batch_sizes() == {2: 4}
    finally:
        for servicer, running in ((one_servicer, one), (batch_servicer, batching)):
            running.stop(grace=None)
            servicer.close()
    for session_alone, session_one_at_a_time in zip(alone, one_at_a_time):  # max_batch 1: bit for bit
        for want, got in zip(session_alone, session_one_at_a_time):
            if hasattr(want, "position"):
                np.testing.assert_array_equal(got.position, want.position)
                np.testing.assert_array_equal(got.quaternion, want.quaternion)
            else:
                np.testing.assert_array_equal(got.actions, want.actions)
    for session_alone, session_together in zip(alone, together):
        for want, got in zip(session_alone, session_together):
            if hasattr(want, "position"):
                np.testing.assert_allclose(got.position, want.position, rtol=0, atol=ATOL)
                np.testing.assert_allclose(got.quaternion, want.quaternion, rtol=0, atol=ATOL)
                assert abs(got.gripper - want.gripper) <= ATOL and got.next_mode == want.next_mode
            else:
                np.testing.assert_allclose(got.actions, want.actions, rtol=0, atol=ATOL)
                np.testing.assert_array_equal(got.modes, want.modes)
                assert got.next_mode == want.next_mode


def test_a_lone_robot_on_a_batching_server_does_not_wait_for_batch_mates(checkpoints) -> None:
    servicer, running = _serve(checkpoints, max_batch=8, wait_s=3.0)
    try:
        with PolicyClient(running.address, timeout_s=60.0) as client:
            client.reset(seed=0)
            obs = make_obs(1)
            client.act_keypose(obs)  # warm-up
            started = time.monotonic()
            client.act_keypose(obs)
            client.act_dense(obs)
            assert time.monotonic() - started < 3.0  # a 3 s wait per call would show
    finally:
        running.stop(grace=None)
        servicer.close()


def test_the_concurrent_clients_bench_measures_both_servers(checkpoints) -> None:
    obs = make_obs(3) | {"target_point_world": np.array([0.5, 0.0, 0.4])}
    out = measure_concurrent(
        str(checkpoints), obs, clients=2, requests=2, warmup=1, max_batch=2, wait_ms=5.0, threads=1, rounds=1
    )
    for label in ("one_at_a_time", "batched"):
        for kind in ("keypose", "dense"):
            result = out[label][kind]
            assert (
                result["acts_per_s"] > 0
                and result["latency_ms"]["n"] == 4
                and result["one_client_latency_ms"]["n"] == 2
            )
        assert set(out[label]["batch_sizes"]) == {"keypose", "dense"}  # as the server printed them on shutdown
    assert set(out["one_at_a_time"]["batch_sizes"]["dense"]) == {"1"}
    assert set(out["throughput_ratio"]) == {"keypose", "dense"}
    assert set(out["model_forward_ms"]["dense"]) == {"batch_1_ms", "batch_2_ms", "per_item_speedup"}


def test_cli_refuses_bad_batching_flags(checkpoints) -> None:
    for flags, message in (
        (["--max-batch", "0"], "--max-batch must be >= 1"),
        (["--batch-wait-ms", "-1"], "--batch-wait-ms"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "homer.cli", "policy", "serve", "--port", "0", "--policy", str(checkpoints), *flags],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 2 and message in done.stderr, done.stderr
