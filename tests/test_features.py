"""Feature networks learn what they should on tiny problems: the point-cloud autoencoder tells a
cube from a cylinder, the forward model uses its context to tell two frictions apart, the action
autoencoder reconstructs actions; plus the data pipeline and an end-to-end encode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401
from srsa_jax.errors import SrsaError
from srsa_jax.features import actions, behavior, data, dynamics, pipeline, pointnet, store


def cube_surface(rng, n, half=0.01):
    axis = rng.integers(0, 3, n)
    points = rng.uniform(-half, half, (n, 3))
    points[np.arange(n), axis] = np.where(rng.uniform(size=n) < 0.5, -half, half)
    return points


def cylinder_surface(rng, n, radius=0.01, height=0.02):
    side, cap = 2 * np.pi * radius * height, np.pi * radius**2
    on_side = rng.uniform(size=n) < side / (side + 2 * cap)
    angle = rng.uniform(0, 2 * np.pi, n)
    r = np.where(on_side, radius, radius * np.sqrt(rng.uniform(size=n)))
    z = np.where(
        on_side,
        rng.uniform(-height / 2, height / 2, n),
        np.where(rng.uniform(size=n) < 0.5, -height / 2, height / 2),
    )
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], -1)


def small_geometry_config():
    config = pointnet.default_config()
    config.update(
        num_points=128,
        pool_points=512,
        batch_size=16,
        epochs=400,
        steps_per_log=20,
        point_features=(32, 64, 128),
        head_features=(64,),
        decoder_features=(64, 128),
        rotation_augment="yaw",
    )
    return config


def test_autoencoder_separates_cube_from_cylinder():
    rng = np.random.default_rng(0)
    config = small_geometry_config()
    pools = np.stack(
        [
            data.normalize_cloud(cube_surface(rng, 512), config.cloud_scale),
            data.normalize_cloud(cylinder_surface(rng, 512), config.cloud_scale),
        ]
        * 8
    )
    params, losses = pointnet.train_geometry(
        jax.random.PRNGKey(0), pools.astype(np.float32), config
    )
    assert losses[-1] < 0.6 * losses[0]

    clouds, labels = [], []
    for label, surface in enumerate((cube_surface, cylinder_surface)):
        for sample in range(6):  # fresh samplings, random yaw rotations
            points = data.normalize_cloud(surface(rng, 256), config.cloud_scale)
            key = jax.random.PRNGKey(100 + 10 * label + sample)
            rotation = np.asarray(data.random_rotations(key, (), "yaw"))
            clouds.append(points @ rotation.T)
            labels.append(label)
    latents = np.asarray(
        pointnet.encode_clouds(params, jnp.asarray(np.stack(clouds), jnp.float32), config)
    )
    labels = np.asarray(labels)
    distance = np.linalg.norm(latents[:, None] - latents[None], axis=-1)
    same = (labels[:, None] == labels[None]) & ~np.eye(len(labels), dtype=bool)
    different = labels[:, None] != labels[None]
    assert distance[different].mean() > 1.5 * distance[same].mean()
    nearest = np.argmin(distance + np.eye(len(labels)) * 1e9, axis=1)
    assert np.all(labels[nearest] == labels)


def point_mass_trajectories(rng, friction, num_traj=24, steps=48, dt=0.05):
    """An overdamped point mass: velocity = force / friction, so each step moves a_t * dt / c."""
    force = np.zeros((num_traj, 3))
    positions, acts = [np.zeros((num_traj, 3))], []
    for _ in range(steps):
        force = 0.7 * force + 0.3 * rng.uniform(-1, 1, (num_traj, 3))
        action = np.concatenate([force, np.zeros((num_traj, 3))], axis=1)
        acts.append(action)
        positions.append(positions[-1] + 0.01 * dt * force / friction * 20)
    pos = np.stack(positions[:-1], axis=1).astype(np.float32)
    quat = np.broadcast_to([1.0, 0, 0, 0], (*pos.shape[:2], 4)).astype(np.float32)
    return {
        "fingertip_pos": pos,
        "fingertip_quat": quat,
        "action": np.stack(acts, 1).astype(np.float32),
    }


def normalised_batch(trajectories, ids, norms=None):
    raw = data.stack_trajectories(trajectories, ids, include_joint_pos=False)
    if norms is None:
        norms = (
            data.fit_normalizer(np.asarray(raw.states)),
            data.fit_normalizer(np.asarray(raw.actions)),
        )
    state_norm, action_norm = norms
    return data.TrajectoryBatch(state_norm(raw.states), action_norm(raw.actions)), norms


def test_forward_model_uses_context_to_tell_frictions_apart():
    rng = np.random.default_rng(1)
    ids = ("low", "high")
    frictions = {"low": 1.0, "high": 4.0}
    train, norms = normalised_batch(
        {t: point_mass_trajectories(rng, frictions[t], num_traj=64) for t in ids}, ids
    )
    held_out, _ = normalised_batch(
        {t: point_mass_trajectories(rng, frictions[t], num_traj=8) for t in ids}, ids, norms
    )
    config = dynamics.default_config()
    config.update(epochs=600, steps_per_log=100)  # 2 x 64 trajectories: one step an epoch
    params, losses = dynamics.train_dynamics(jax.random.PRNGKey(0), train, config)
    model = dynamics.make_model(config, train.states.shape[-1])

    def segments_of(batch, task, key, count=1024):
        return data.sample_segments(
            key,
            batch.states[task : task + 1],
            batch.actions[task : task + 1],
            count,
            config.horizon,
        )

    low, high = (
        segments_of(held_out, 0, jax.random.PRNGKey(6)),
        segments_of(held_out, 1, jax.random.PRNGKey(7)),
    )
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), low, high)
    learned = float(dynamics.forward_loss(model, params, both))
    constant = float(jnp.mean((both.next_state - both.next_state.mean(0)) ** 2))
    persistence = float(jnp.mean((both.next_state - both.state) ** 2))
    assert learned < 0.05 * constant
    assert learned < 0.1 * persistence
    # The friction is only in the context: the other friction's segments spoil the prediction.
    swapped = low.replace(context=high.context)
    assert float(dynamics.forward_loss(model, params, swapped)) > 3.0 * float(
        dynamics.forward_loss(model, params, low)
    )

    # Forward retrieval: held-out mean embeddings lie nearest their own friction's training mean.
    def mean_embedding(segments):
        return np.asarray(
            model.apply(params, segments.context, method=dynamics.DynamicsModel.encode)
        ).mean(0)

    train_means = [
        mean_embedding(segments_of(train, k, jax.random.PRNGKey(8 + k))) for k in range(2)
    ]
    for k, segments in enumerate((low, high)):
        distances = [np.linalg.norm(mean_embedding(segments) - m) for m in train_means]
        assert np.argmin(distances) == k


def test_action_autoencoder_reconstructs_actions():
    rng = np.random.default_rng(2)
    batch, _ = normalised_batch({"a": point_mass_trajectories(rng, 1.0)}, ("a",))
    config = actions.default_config()
    config.update(epochs=100, steps_per_log=20)
    params, losses = actions.train_actions(jax.random.PRNGKey(0), batch, config)
    model = actions.make_model(config, batch.actions.shape[-1])
    segments = data.sample_segments(
        jax.random.PRNGKey(3), batch.states, batch.actions, 1024, config.horizon
    )
    error = float(actions.reconstruction_loss(model, params, segments))
    variance = float(jnp.mean((segments.context_actions - segments.context_actions.mean(0)) ** 2))
    assert error < 0.25 * variance
    assert losses[-1] < losses[0]


def test_behavior_vae_embeddings_separate_tasks():
    rng = np.random.default_rng(3)
    first = point_mass_trajectories(rng, 1.0)
    second = point_mass_trajectories(rng, 1.0)
    second["action"] = second["action"] + np.array([1.5, 0, 0, 0, 0, 0], np.float32)
    batch, _ = normalised_batch({"a": first, "b": second}, ("a", "b"))
    config = behavior.default_config()
    config.update(epochs=40, steps_per_log=10)
    params, losses = behavior.train_behavior(jax.random.PRNGKey(0), batch, config)
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    pairs_a = behavior.sample_pairs(jax.random.PRNGKey(1), batch.states[:1], batch.actions[:1], 200)
    pairs_b = behavior.sample_pairs(jax.random.PRNGKey(2), batch.states[1:], batch.actions[1:], 200)
    za = np.asarray(behavior.embed_pairs(params, pairs_a, config))
    zb = np.asarray(behavior.embed_pairs(params, pairs_b, config))
    both = np.concatenate([za, zb])
    nearest = np.argmin(np.linalg.norm(both[:, None] - both[None], axis=-1) + np.eye(400) * 1e9, 1)
    assert np.mean((nearest < 200) == (np.arange(400) < 200)) > 0.9


def test_segments_are_the_right_steps():
    states = jnp.arange(2 * 20 * 2, dtype=jnp.float32).reshape(2, 20, 2)
    acts = -states[..., :1]
    seg = data.gather_segments(states, acts, jnp.array([1]), jnp.array([3]), horizon=4)
    np.testing.assert_array_equal(seg.state[0], states[1, 7])
    np.testing.assert_array_equal(seg.action[0], acts[1, 7])
    np.testing.assert_array_equal(seg.next_state[0], states[1, 8])
    expected = jnp.concatenate([states[1, 3:7], acts[1, 3:7]], -1).reshape(-1)
    np.testing.assert_array_equal(seg.context[0], expected)
    np.testing.assert_array_equal(seg.context_actions[0], acts[1, 3:7].reshape(-1))


def test_states_are_relative_and_quaternions_canonical():
    pos = np.array([[[1.0, 2, 3], [1.5, 2, 3]]], np.float32)
    quat = np.array([[[0.001, -1.0, 0, 0], [0.6, 0.8, 0, 0]]], np.float32)
    joints = np.ones((1, 2, 7), np.float32)
    states = data.trajectory_states(
        {"fingertip_pos": pos, "fingertip_quat": quat, "joint_pos": joints}, include_joint_pos=True
    )
    np.testing.assert_allclose(states[0, :, :3], [[0, 0, 0], [0.5, 0, 0]])
    np.testing.assert_allclose(states[0, 0, 3:7], [-0.001, 1, 0, 0])
    np.testing.assert_allclose(states[0, 1, 3:7], [0.6, 0.8, 0, 0])
    assert states.shape == (1, 2, 14)


def test_split_tasks_is_seeded_and_disjoint():
    ids = [f"t{i:02d}" for i in range(20)]
    split = data.split_tasks(ids, 0.1, seed=0)
    assert len(split.test) == 2 and len(split.train) == 18
    assert not set(split.test) & set(split.train)
    assert data.split_tasks(list(reversed(ids)), 0.1, seed=0) == split
    assert data.parse_split("random:0.1:seed0", ids) == split
    assert data.split_tasks(ids, 0.1, seed=1) != split
    assert data.parse_split("test:t03,t05", ids).test == ("t03", "t05")
    with pytest.raises(SrsaError, match="random:FRACTION"):
        data.parse_split("half", ids)


def tiny_pipeline_config():
    config = pipeline.default_config()
    config.geometry.update(
        num_points=64,
        pool_points=128,
        batch_size=8,
        epochs=5,
        point_features=(16, 32),
        head_features=(32,),
        decoder_features=(32,),
    )
    config.dynamics.update(epochs=3, encoder_features=(32, 32), forward_features=(32, 32))
    config.action.update(epochs=3, encoder_features=(32, 32), decoder_features=(32, 32))
    config.behavior.update(epochs=3, pairs_per_task=50)
    config.encode.update(cloud_samplings=2, segment_stride=4, srsa_samples=3)
    return config


def synthetic_task_data(config, frictions=(1.0, 2.0, 4.0)):
    rng = np.random.default_rng(4)
    ids = tuple(f"task{i}" for i in range(len(frictions)))
    trajectories = {
        t: point_mass_trajectories(rng, f, num_traj=6, steps=30)
        for t, f in zip(ids, frictions, strict=True)
    }
    shapes = [cube_surface, cylinder_surface, cube_surface]
    pools = np.stack(
        [
            np.stack([data.normalize_cloud(shapes[i](rng, config.geometry.pool_points), 0.02)] * 3)
            for i in range(len(ids))
        ]
    ).astype(np.float32)
    return pipeline.build_task_data(ids, pools, trajectories, config)


@pytest.fixture(scope="module")
def trained():
    """Tiny encoders trained once on three synthetic tasks, shared by the tests below."""
    config = tiny_pipeline_config()
    task_data, state_norm, action_norm = synthetic_task_data(config)
    encoders, losses = pipeline.train_feature_encoders(task_data, state_norm, action_norm, config)
    return config, task_data, encoders, losses


def test_train_and_encode_end_to_end(trained):
    config, task_data, encoders, losses = trained
    assert set(losses) == {"geometry_chamfer", "dynamics_mse", "action_mse", "behavior_elbo"}
    records = pipeline.encode_tasks(encoders, task_data)
    assert [r.task_id for r in records] == list(task_data.task_ids)
    for record in records:
        assert record.geometry.shape == (96,)
        assert record.dynamics.shape == (32,) and record.action.shape == (32,)
        assert record.concatenated.shape == (160,)
        assert record.behavior.shape == (50, config.behavior.latent_dim)
        assert record.signatures.shape == (6, 39)
        assert record.srsa_samples is None
    # cube (task0, task2) vs cylinder (task1): the same pool of shape gives the same geometry
    assert np.linalg.norm(records[0].geometry - records[2].geometry) < np.linalg.norm(
        records[0].geometry - records[1].geometry
    )
    # a task's features do not depend on which tasks are encoded with it
    alone = pipeline.encode_tasks(encoders, subset(task_data, [1]))[0]
    np.testing.assert_allclose(alone.geometry, records[1].geometry, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(alone.behavior, records[1].behavior, rtol=1e-5, atol=1e-6)


def subset(task_data, indices):
    return pipeline.TaskData(
        task_ids=tuple(task_data.task_ids[i] for i in indices),
        pools=task_data.pools[np.asarray(indices)],
        states=task_data.states[np.asarray(indices)],
        actions=task_data.actions[np.asarray(indices)],
        fingertip_pos=task_data.fingertip_pos[np.asarray(indices)],
    )


def test_store_round_trips_encoders_and_feature_cache(trained, tmp_path):
    config, task_data, encoders, losses = trained
    encoders_id = store.save_encoders(tmp_path, encoders, losses, {"task_ids": ["task0"]})
    loaded, description = store.load_encoders(tmp_path)
    assert description["encoders_id"] == encoders_id
    assert description["config"]["geometry"]["num_points"] == config.geometry.num_points
    assert "last" in description["losses"]["dynamics_mse"]
    assert store.trained_with(description, config)
    changed = config.copy_and_resolve_references()
    changed.geometry.num_points = config.geometry.num_points + 1
    assert not store.trained_with(description, changed)
    before = pipeline.encode_tasks(encoders, task_data)
    after = pipeline.encode_tasks(loaded, task_data)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_allclose(a.concatenated, b.concatenated, rtol=1e-6, atol=1e-7)
    store.write_feature_cache(tmp_path, before, encoders_id)
    cached = store.read_feature_cache(tmp_path, ["task0", "task1", "nope"], encoders_id)
    assert sorted(cached) == ["task0", "task1"]
    np.testing.assert_array_equal(cached["task1"].signatures, before[1].signatures)
    assert store.read_feature_cache(tmp_path, ["task0"], "other-encoders") == {}
    with pytest.raises(SrsaError, match="run srsa features train"):
        store.load_encoders(tmp_path / "missing")


def three_task_matrix(ids) -> data.TransferMatrix:
    """A 3 x 3 transfer matrix over `ids` whose diagonal and task0 <-> task2 pairs transfer."""
    success = np.array([[0.9, 0.1, 0.8], [0.2, 0.9, 0.1], [0.7, 0.2, 0.9]], np.float32)
    return data.TransferMatrix(success, np.full_like(success, 10.0), ids, ids)


def solo_fits(encoders, task_data, matrix, splits, seeds, pcfg) -> list:
    """Each (split, seed)'s F trained alone (train_transfer_predictor), its params."""
    from srsa_jax.features import predictor

    fits = []
    for split, seed in zip(splits, seeds, strict=True):
        pcfg.seed = seed
        result = pipeline.train_transfer_predictor(encoders, task_data, matrix, split, pcfg)
        fits.append(predictor.seed_params(result.params, 0))
    return fits


def assert_same_fits(members, alone) -> None:
    for params, solo in zip(members, alone, strict=True):
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(solo), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_predictor_fine_tunes_saves_and_retrieves(trained, tmp_path):
    from srsa_jax import retrieval
    from srsa_jax.features import predictor

    config, task_data, encoders, losses = trained
    ids = task_data.task_ids
    matrix = three_task_matrix(ids)
    split = data.TaskSplit(train=("task0", "task1"), test=("task2",))
    predictor_config = predictor.default_config()
    predictor_config.update(epochs=4, num_points=32, steps_per_log=2, num_seeds=2)
    result = pipeline.train_transfer_predictor(encoders, task_data, matrix, split, predictor_config)
    assert result.losses.shape == (2, 2)
    predictor_id = store.save_predictor(tmp_path, result, {"split": {"test": ["task2"]}})
    trained_f, finetuned, loaded_config, description = store.load_predictor(tmp_path, 1)
    assert description["predictor_id"] == predictor_id and loaded_config.num_seeds == 2
    samples = pipeline.srsa_feature_samples(finetuned, task_data, config, loaded_config)
    assert samples.shape == (3, config.encode.srsa_samples, 160)
    records = pipeline.encode_tasks(encoders, task_data, finetuned, loaded_config)
    np.testing.assert_allclose(records[0].srsa_samples, samples[0], rtol=1e-5, atol=1e-6)
    ranking = retrieval.retrieve("srsa", records[:2], records[2], predictor=trained_f)
    assert sorted(s for s, _ in ranking) == ["task0", "task1"]
    with pytest.raises(SrsaError, match="not in the predictor's 2 seeds"):
        store.load_predictor(tmp_path, 2)


def test_fs_of_several_splits_train_side_by_side(trained):
    """train_transfer_predictors: one F per (split, seed), each as its solo F; splits whose pairs
    take different steps an epoch train in separate programs, in the order given."""
    from srsa_jax.features import predictor

    config, task_data, encoders, _ = trained
    ids = task_data.task_ids
    matrix = three_task_matrix(ids)
    splits = [
        data.TaskSplit(train=("task0", "task1"), test=("task2",)),
        data.TaskSplit(train=("task1", "task2"), test=("task0",)),
        data.TaskSplit(train=ids, test=()),  # 9 pairs: 3 steps an epoch at batch 4
    ]
    pcfg = predictor.default_config()
    pcfg.update(epochs=2, num_points=32, steps_per_log=2, batch_size=4)
    seeds = [5, 6, 5]
    alone = solo_fits(encoders, task_data, matrix, splits, seeds, pcfg)
    for at_once in (9, 1):  # side by side, and one program a member
        members = pipeline.train_transfer_predictors(
            encoders, task_data, matrix, splits, seeds, pcfg, members_at_once=at_once
        )
        assert_same_fits(members, alone)


def test_fs_that_do_not_fit_the_memory_side_by_side_train_in_halves(trained, monkeypatch):
    """A program of Fs the device has no memory for trains again as two of half its members,
    each F as its solo F; an F that does not fit alone is one line naming what to lower."""
    from srsa_jax.features import predictor

    config, task_data, encoders, _ = trained
    ids = task_data.task_ids
    matrix = three_task_matrix(ids)
    split = data.TaskSplit(train=("task0", "task1"), test=("task2",))
    pcfg = predictor.default_config()
    pcfg.update(epochs=2, num_points=32, steps_per_log=2, batch_size=4)
    seeds = [5, 6, 7]
    alone = solo_fits(encoders, task_data, matrix, [split] * 3, seeds, pcfg)
    real = predictor.train_predictors
    programs = []

    def small_device(pair_sets, *args, **kwargs):
        programs.append(len(pair_sets))
        if len(pair_sets) > 1:
            raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 26 GB")
        return real(pair_sets, *args, **kwargs)

    monkeypatch.setattr(predictor, "train_predictors", small_device)
    said = []
    members = pipeline.train_transfer_predictors(
        encoders, task_data, matrix, [split] * 3, seeds, pcfg, print_fn=said.append
    )
    assert programs == [3, 2, 1, 1, 1]
    assert said[0] == "F x 3 does not fit the device's memory: 2 and 1 a program instead"
    assert_same_fits(members, alone)

    def no_memory(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 26 GB")

    monkeypatch.setattr(predictor, "train_predictors", no_memory)
    with pytest.raises(SrsaError, match="one F does not fit the device's memory"):
        pipeline.train_transfer_predictors(encoders, task_data, matrix, [split], [5], pcfg)


def test_retrieve_cli_prints_a_ranking(trained, tmp_path, capsys):
    import json

    from srsa_jax.cli import main

    _, task_data, encoders, losses = trained
    features_dir = tmp_path / "features"
    encoders_id = store.save_encoders(features_dir, encoders, losses, {"dataset_dir": None})
    store.write_feature_cache(features_dir, pipeline.encode_tasks(encoders, task_data), encoders_id)
    library = tmp_path / "library"
    for task_id in ("task0", "task1"):  # the layout srsa_jax.library reads
        (library / task_id / "checkpoint").mkdir(parents=True)
        (library / task_id / "checkpoint" / "params").write_text("stand-in")
        (library / task_id / "skill.json").write_text(
            json.dumps({"task_id": task_id, "network_fingerprint": "net"})
        )
    args = ["retrieve", "--target", "task2", "--library", str(library)]
    args += ["--features", str(features_dir)]
    assert main([*args, "--method", "geometry"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "minus L2 distance" in lines[0] and lines[1].split() == ["rank", "source", "score"]
    assert [line.split()[1] for line in lines[2:]] == ["task0", "task1"]  # task0 is a cube too
    assert main([*args, "--method", "signature", "--top", "1"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 3
    assert main([*args, "--method", "nearest"]) == 2
    assert "unknown retrieval method" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["retrieve", "--method", "l2", "--target", "task2", "--library", str(empty),
                 "--features", str(features_dir)]) == 2  # fmt: skip
    assert "is empty: add skills with srsa library add/build" in capsys.readouterr().err
