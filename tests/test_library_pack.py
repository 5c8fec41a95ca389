"""Skill packs: float16 halves a skill and int8 halves it again, unpacking gives back the same
network (fingerprint, normaliser, records) with parameters within the dtype's rounding, and
clashes or bad files are one-line errors."""

import jax
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import cli
from srsa_jax.agents import checkpoint, networks
from srsa_jax.errors import SrsaError
from srsa_jax.library import SkillLibrary
from srsa_jax.library_pack import pack_skills, unpack_skills

IDS = ["pm-0", "pm-1", "pm-2"]


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("pack")
    library = SkillLibrary(root / "lib")
    for i, task_id in enumerate(IDS):
        agent = networks.init_agent_params(
            jax.random.PRNGKey(i), 4, 3, 2, lstm_size=16, actor_hidden_sizes=(32,),
            critic_hidden_sizes=(32,),
        )  # fmt: skip
        tree = {
            "actor": agent.actor,
            "critic": agent.critic,
            "normalizer": checkpoint.normalizer_to_dict(networks.init_normalizer(4, 3)),
        }
        checkpoint.write_policy(root / task_id, jax.tree.map(np.asarray, tree), {"name": task_id})
        library.add(task_id, root / task_id, {"success": {"rate": 0.25 * i}, "task_set": "pm"})
    return library


def test_pack_halves_a_skill_and_unpack_gives_the_same_network(library, tmp_path):
    half = pack_skills(library, IDS, tmp_path / "half.npz")
    full = pack_skills(library, IDS, tmp_path / "full.npz", dtype="float32")
    assert half["skills"] == 3 and half["bytes"] < full["bytes"]
    arrays = np.load(tmp_path / "half.npz")
    weights = [k for k in arrays.files if "'actor'" in k or "'critic'" in k]
    assert weights and all(arrays[k].dtype == np.float16 for k in weights)
    assert all(arrays[k].dtype != np.float16 for k in arrays.files if "'normalizer'" in k)

    other = SkillLibrary(tmp_path / "other")
    assert sorted(unpack_skills(tmp_path / "half.npz", other)) == IDS
    for i, task_id in enumerate(IDS):
        before, after = library.get(task_id), other.get(task_id)
        assert after.network_fingerprint == before.network_fingerprint
        assert after.success == pytest.approx(0.25 * i)
        assert after.meta["packed"] == {"uid": before.uid, "dtype": "float16"}
        a = checkpoint.load_agent_bundle(before.checkpoint_path)
        b = checkpoint.load_agent_bundle(after.checkpoint_path)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=2e-3, atol=1e-4)
            assert np.asarray(y).dtype == np.float32
        for x, y in zip(jax.tree.leaves(a.normalizer), jax.tree.leaves(b.normalizer), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
    with pytest.raises(SrsaError, match="already in"):
        unpack_skills(tmp_path / "half.npz", other)
    assert sorted(unpack_skills(tmp_path / "half.npz", other, overwrite=True)) == IDS


def test_int8_pack_keeps_every_weight_within_half_a_step_of_its_column(library, tmp_path):
    """Each matrix comes back within half its column's quantisation step (absmax / 127 / 2),
    biases within float16 rounding, the normaliser exactly."""
    assert pack_skills(library, IDS, tmp_path / "quarter.npz", dtype="int8")["dtype"] == "int8"
    other = SkillLibrary(tmp_path / "other")
    assert sorted(unpack_skills(tmp_path / "quarter.npz", other)) == IDS
    for task_id in IDS:
        a = checkpoint.load_agent_bundle(library.get(task_id).checkpoint_path)
        b = checkpoint.load_agent_bundle(other.get(task_id).checkpoint_path)
        assert other.get(task_id).meta["packed"]["dtype"] == "int8"
        matrices = 0
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
            x, y = np.asarray(x), np.asarray(y)
            assert y.dtype == np.float32 and y.shape == x.shape
            if x.ndim < 2:
                np.testing.assert_allclose(y, x, rtol=2e-3, atol=1e-4)
                continue
            matrices += 1
            step = np.abs(x).max(axis=tuple(range(x.ndim - 1))) / 127.0
            assert np.all(np.abs(y - x) <= 0.5 * step + 1e-7)
            assert not np.array_equal(y, x)  # quantised, not stored as it was
        assert matrices >= 4
        for x, y in zip(jax.tree.leaves(a.normalizer), jax.tree.leaves(b.normalizer), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_int8_halves_a_float16_skill_of_the_paper_network(tmp_path):
    """The paper's network (LSTM 256, MLPs 256-128-64; 448k parameters): int8 about half the
    float16 pack."""
    agent = networks.init_agent_params(jax.random.PRNGKey(0), 24, 44, 6)
    tree = {
        "actor": agent.actor,
        "critic": agent.critic,
        "normalizer": checkpoint.normalizer_to_dict(networks.init_normalizer(24, 44)),
    }
    checkpoint.write_policy(tmp_path / "skill", jax.tree.map(np.asarray, tree), {"name": "big"})
    library = SkillLibrary(tmp_path / "lib")
    library.add("big", tmp_path / "skill", {"success": {"rate": 1.0}, "task_set": "pm"})
    half = pack_skills(library, ["big"], tmp_path / "half.npz")["bytes"]
    quarter = pack_skills(library, ["big"], tmp_path / "quarter.npz", dtype="int8")["bytes"]
    assert 0.8e6 < half < 0.95e6 and quarter < 0.55 * half


def test_pack_and_unpack_from_the_command_line(library, tmp_path, capsys):
    pack = tmp_path / "two.npz"
    argv = ["library", "pack", "--library", str(library.path), "--tasks", "pm-0,pm-2"]
    assert cli.main(argv + ["--out", str(pack)]) == 0
    assert "packed 2 skills (float16)" in capsys.readouterr().out
    assert cli.main(["library", "unpack", str(pack), "--library", str(tmp_path / "new")]) == 0
    assert sorted(SkillLibrary(tmp_path / "new").task_ids()) == ["pm-0", "pm-2"]
    assert cli.main(["library", "pack", "--library", str(library.path), "--tasks", "nope",
                     "--out", str(pack)]) == 2  # fmt: skip
    assert "nope" in capsys.readouterr().err
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert cli.main(["library", "unpack", str(tmp_path / "bad.npz"), "--library",
                     str(tmp_path / "new")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "bad.npz" in err and len(err.strip().splitlines()) == 1


def test_pack_per_file_splits_the_skills_and_every_part_unpacks(library, tmp_path, capsys):
    out = tmp_path / "parts" / "skills.npz"
    out.parent.mkdir()
    argv = ["library", "pack", "--library", str(library.path), "--out", str(out)]
    assert cli.main(argv + ["--per-file", "2"]) == 0
    parts = sorted(out.parent.glob("skills-*.npz"))
    assert [p.name for p in parts] == ["skills-1.npz", "skills-2.npz"]
    target = tmp_path / "joined"
    for part in parts:
        assert cli.main(["library", "unpack", str(part), "--library", str(target)]) == 0
    assert sorted(SkillLibrary(target).task_ids()) == sorted(library.task_ids())
    capsys.readouterr()
    assert cli.main(argv + ["--per-file", "0"]) == 2
    assert "--per-file" in capsys.readouterr().err
