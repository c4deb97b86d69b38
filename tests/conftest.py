"""Shared fixtures: the open body model (float32 and float64), a tiny SMPL-layout model and
a small aligned synthetic sequence."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from clothcap_torch.body import load_body_model
from clothcap_torch.config.sections import limit_blas_threads

torch.set_flush_denormal(True)
limit_blas_threads(1)   # as runs do (runtime.blas_threads): spinning BLAS threads slow torch's
# Under pytest-xdist (the README's ``-n 2``) the workers share the cores: torch gets its share
# in each, not every core in every worker.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // _workers))

#: The session fixtures of one aligned sequence and what is built on it, each stage in turn.
PIPELINE_FIXTURES = {"aligned", "segmented", "tracked", "undressed"}


def pytest_collection_modifyitems(config, items):
    """Every test that uses the pipeline fixtures runs on one xdist worker (``--dist
    loadgroup``, pyproject.toml), so that the sequence is aligned, segmented and tracked
    once, not once on each worker."""
    for item in items:
        if PIPELINE_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group("pipeline"))


@pytest.fixture(scope="session")
def open_model():
    return load_body_model("open")


@pytest.fixture(scope="session")
def aligned(tmp_path_factory):
    """A 4-frame synthetic tshirt_longpants sequence (30k points) and its alignment:
    ``(sequence folder, alignment output folder, model, align result)``."""
    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.stages.align.driver import align_sequence
    from clothcap_torch.synth import synthesize

    root = tmp_path_factory.mktemp("align")
    seq = root / "seq"
    synthesize(seq, SynthConfig(garments="tshirt_longpants", frames=4, points=30_000, seed=2))
    out = root / "out"
    model = load_body_model("open")
    result = align_sequence(seq, out, model, load_config(), workers=0)
    return seq, out, model, result


@pytest.fixture(scope="session")
def segmented(aligned, tmp_path_factory):
    """``aligned``'s sequence segmented (tshirt_longpants), in a copy of its output folder:
    ``(sequence folder, output folder, model)``."""
    import shutil

    from clothcap_torch.cli import main

    seq, out, model, _ = aligned
    copy = tmp_path_factory.mktemp("seg") / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    assert main(["segment", str(copy), "--garments", "tshirt_longpants"]) == 0
    return seq, copy, model


@pytest.fixture(scope="session")
def tracked(segmented, tmp_path_factory):
    """``segmented``'s multi-cloth alignment, in a copy: ``(sequence, output folder, model)``."""
    import shutil

    from clothcap_torch.cli import main

    seq, out, model = segmented
    copy = tmp_path_factory.mktemp("mc") / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("garments"))
    assert main(["track-garments", str(copy)]) == 0
    return seq, copy, model


@pytest.fixture(scope="session")
def undressed(tracked, tmp_path_factory):
    """``tracked``'s run undressed (the sequence names its minimal scan), in a copy:
    ``(sequence, output folder, model)``."""
    import shutil

    from clothcap_torch.cli import main

    seq, out, model = tracked
    copy = tmp_path_factory.mktemp("undress") / "out"
    shutil.copytree(out, copy)
    assert main(["undress", str(copy)]) == 0
    return seq, copy, model


@pytest.fixture(scope="session")
def open_model64():
    return load_body_model("open", dtype=torch.float64)


def make_smpl_arrays(num_vertices: int = 120, num_betas: int = 10, num_joints: int = 24,
                     seed: int = 0) -> dict:
    """Random arrays in SMPL's exact key layout (a stand-in: SMPL files cannot be shipped).

    Joints sit on a random tree in SMPL's parent order; each vertex is skinned to up to three
    joints; J_regressor is a sparse convex combination of vertices, as in SMPL.
    """
    from clothcap_torch.body.parts import JOINT_NAMES_BY_COUNT, SMPL_PARENTS

    rng = np.random.default_rng(seed)
    V, K = num_vertices, num_joints
    if K == 24:
        parents = np.array(SMPL_PARENTS)
    else:
        parents = np.array([-1] + [int(rng.integers(0, k)) for k in range(1, K)])
    assert len(JOINT_NAMES_BY_COUNT.get(K, ())) in (0, K)
    v_template = rng.normal(scale=0.3, size=(V, 3))
    weights = np.zeros((V, K))
    for v in range(V):
        js = rng.choice(K, size=3, replace=False)
        weights[v, js] = rng.dirichlet(np.ones(3))
    reg = np.zeros((K, V))
    for k in range(K):
        vs = rng.choice(V, size=6, replace=False)
        reg[k, vs] = rng.dirichlet(np.ones(6))
    import scipy.sparse

    kintree = np.stack([parents, np.arange(K)]).astype(np.int64)
    kintree[0, 0] = 4294967295  # how the official files store the root's parent
    return {
        "v_template": v_template,
        "f": rng.integers(0, V, size=(2 * V, 3)).astype(np.uint32),
        "shapedirs": rng.normal(scale=0.01, size=(V, 3, num_betas)),
        "posedirs": rng.normal(scale=0.001, size=(V, 3, 9 * (K - 1))),
        "J_regressor": scipy.sparse.csc_matrix(reg),
        "weights": weights,
        "kintree_table": kintree.astype(np.uint32) if K == 24 else kintree,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
