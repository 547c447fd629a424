"""Several Python threads share one set: same answers as one thread."""

import threading

import numpy as np

import legible
from conftest import MODELS, TARGETS


def test_threads_share_a_set():
    s = legible.PolicySet.load(TARGETS / "set.toml")
    states = np.load(TARGETS / "states.npy")
    want = [s.act(states[i : i + 8], "left").actions for i in range(0, 64, 8)]
    errors = []

    def worker(k):
        try:
            for rep in range(50):
                i = (k + rep) % 8
                got = s.act(states[i * 8 : i * 8 + 8], "left").actions
                np.testing.assert_array_equal(got, want[i])
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors


def test_threads_share_a_model_and_an_episode():
    m = legible.Model.load(MODELS / "cartpole" / "cartpole.onnx")
    states = np.load(MODELS / "cartpole" / "states.npy")
    want = m.run(states)
    s = legible.PolicySet.load(TARGETS / "set.toml")
    ep = s.episode("left", n=64)
    results = []

    def worker():
        for _ in range(20):
            np.testing.assert_allclose(m.run(states), want)
        # Concurrent steps on one Episode are serialised, never torn.
        ep.step(states)
        results.append(True)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4
    np.testing.assert_allclose(ep.belief.sum(axis=1), 1.0, atol=1e-9)


def test_set_threads():
    before = legible.get_threads()
    legible.set_threads(2)
    assert legible.get_threads() == 2
    s = legible.PolicySet.load(TARGETS / "set.toml")
    states = np.repeat(np.load(TARGETS / "states.npy"), 8, axis=0)
    two = s.q_values(states)
    legible.set_threads(1)
    np.testing.assert_allclose(s.q_values(states), two, atol=1e-6)
    legible.set_threads(before)


def test_bad_simd_level_fails_the_import():
    """A bad LEGIBLE_SIMD is a ValueError naming it at `import legible`,
    as the CLI's exit 2, not a silent fall-back to the detected level."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, LEGIBLE_SIMD="avx9")
    r = subprocess.run(
        [sys.executable, "-c", "import legible"], capture_output=True, text=True, env=env
    )
    assert r.returncode != 0
    assert "LEGIBLE_SIMD" in r.stderr and "avx9" in r.stderr
    assert "ValueError" in r.stderr
