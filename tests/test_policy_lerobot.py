"""The policy through LeRobot's own machinery: dataset -> make_policy / make_pre_post_processors -> forward,
select_action, save_pretrained / from_pretrained, and the errors a user can hit."""

import json

import pytest
import torch

from synthetic_scene import frame, to_policy_batch

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_peract3d import schema
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
from tiny_configs import TINY_POLICY


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two short episodes of the synthetic box scene, written and read back by LeRobotDataset."""
    root = tmp_path_factory.mktemp("ds") / "peract3d_test"
    ds = LeRobotDataset.create("local/peract3d_test", fps=schema.FPS, features=schema.dataset_features(),
                               root=root, robot_type="panda", use_videos=False)
    for ep, drawer in enumerate(("top", "bottom")):
        for i in range(3):
            f = frame(box_centre=(0.1 + 0.05 * i, 0.05 * ep, 0.9), drawer=drawer, seed=10 * ep + i)
            ds.add_frame(f)
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset("local/peract3d_test", root=root, depth_output_unit="m")


def first_batch(ds, n=4):
    return next(iter(torch.utils.data.DataLoader(ds, batch_size=n, shuffle=False, num_workers=0)))


def build(ds, **kw):
    cfg = PerAct3DConfig(**{**TINY_POLICY, **kw})
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return cfg, policy, pre, post


def test_dataset_features_reach_the_policy(dataset):
    cfg, policy, pre, post = build(dataset)
    assert isinstance(policy, PerAct3DPolicy)
    assert set(cfg.required_input_keys()) <= set(cfg.input_features)
    assert tuple(cfg.output_features[schema.ACTION_KEY].shape) == (schema.ACTION_DIM,)
    assert tuple(cfg.input_features[schema.depth_key("front")].shape) == (1, schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH)


def test_train_step_and_select_action(dataset):
    cfg, policy, pre, post = build(dataset)
    batch = pre(first_batch(dataset))
    assert batch[schema.rgb_key("front")].max() <= 1.0  # processors leave RGB in [0, 1]
    depth = batch[schema.depth_key("front")]
    assert depth[depth > 0].median() < 3  # metres, not normalized
    policy.train()
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and {"translation", "rotation", "occupancy", "rgb"} <= set(info)
    loss.backward()
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    opt.step()
    moved = [k for k, v in policy.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert any(k.startswith("model.local_decoder.") for k in moved) and any("action_mlp" in k for k in moved)
    with torch.no_grad():
        assert policy.forward(batch)[0] < loss  # the step lowered the loss on its own batch (dropout aside:
        # the tiny model's first step moves it by several nats)

    policy.eval()
    policy.reset()
    item = dataset[0]  # one unbatched frame, as at inference
    obs = {k: v for k, v in item.items() if k.startswith("observation.")} | {"task": item["task"]}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, schema.ACTION_DIM)
    chunk = policy.predict_action_chunk(pre(obs))
    assert chunk.shape == (1, 1, schema.ACTION_DIM)

    # the eval env's layout, depth (B, H, W, 1): refused as it is, read after the env's own processor
    from lerobot_peract3d.sim.drawer.env_config import RobosuiteDrawerEnv

    env_obs = dict(pre(obs))
    for cam in schema.CAMERAS:
        env_obs[schema.depth_key(cam)] = env_obs[schema.depth_key(cam)].permute(0, 2, 3, 1)
    with pytest.raises(ValueError, match=f"{schema.depth_key(schema.CAMERAS[0])}.*channel-last.*get_env_processors"):
        policy.select_action(env_obs)
    env_pre, _ = RobosuiteDrawerEnv().get_env_processors()
    torch.testing.assert_close(policy.select_action(env_pre(env_obs)), policy.select_action(pre(obs)))


def test_colour_augmentation_recolours_training_scenes_only(dataset):
    from lerobot_peract3d.observation import batch_to_points

    cfg, policy, pre, post = build(dataset, aug_color_prob=1.0)
    batch = pre(first_batch(dataset))
    observed = batch_to_points(batch, cfg).colors  # (B, N, 3)
    seen, voxelize = [], policy.voxelizer
    policy.voxelizer = lambda points, colors, valid: seen.append(colors) or voxelize(points, colors, valid)
    policy.train()
    policy.forward(batch)
    policy.eval()
    policy.forward(batch)
    changed = (seen[0] - observed).abs().amax(-1) > 1e-3  # (B, N)
    assert changed.flatten(1).float().mean(1).min() > 0.5  # every sample recoloured (probability 1)
    torch.testing.assert_close(seen[1], observed)  # never outside training


def test_finger_augmentation_moves_closed_fingers_in_training_only(dataset):
    from lerobot_peract3d.observation import batch_to_points

    cfg, policy, pre, post = build(dataset, aug_finger_m=0.01)
    batch = pre(first_batch(dataset))
    batch[schema.STATE_KEY][:, schema.STATE_SLICES["gripper_open"]] = 0.0  # every sample's gripper closed,
    batch[schema.STATE_KEY][:, schema.STATE_SLICES["fingers"]] = torch.tensor([0.0094, -0.0094])  # on a 1.9 cm bar
    observed = batch_to_points(batch, cfg).proprio  # (B, 4)
    seen, run = [], policy._run_network
    policy._run_network = lambda vox, hidden, proprio, *a, **kw: seen.append(proprio) or run(vox, hidden, proprio,
                                                                                              *a, **kw)
    policy.train()
    policy.forward(batch)
    policy.eval()
    policy.forward(batch)
    assert ((seen[0] - observed)[:, 1:3].abs() > 1e-4).all()  # both fingers of every closed sample moved
    torch.testing.assert_close(seen[1], observed)  # never outside training


def test_save_load_round_trip(dataset, tmp_path):
    cfg, policy, pre, post = build(dataset)
    policy.train()
    loss, _ = policy.forward(pre(first_batch(dataset)))
    loss.backward()
    torch.optim.SGD(policy.parameters(), lr=0.1).step()  # move away from the init
    policy.eval()
    batch = pre(first_batch(dataset))
    before = policy.select_action(batch)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    assert (tmp_path / "model.safetensors").exists() and (tmp_path / "config.json").exists()
    loaded = PerAct3DPolicy.from_pretrained(tmp_path)
    assert isinstance(loaded.config, PerAct3DConfig) and loaded.config.voxel_size == 40
    for (k, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    after = loaded.select_action(pre2(first_batch(dataset)))
    torch.testing.assert_close(before, after, rtol=0, atol=0)


def assert_same_scene(policy: PerAct3DPolicy, batch: dict, reference: dict, reference_policy=None) -> None:
    """The policy reads `batch` as the same scene as `reference_policy` (default the same) reads `reference`: points within float rounding of the unit's
    scale, the same valid pixels, proprio and tasks. (Their actions may still differ: an untrained net's near-ties
    flip on a point that rounding moves across a voxel boundary.)"""
    got, want = policy._observation(batch), (reference_policy or policy)._observation(reference)
    torch.testing.assert_close(got[0], want[0], atol=1e-4, rtol=0)
    assert torch.equal(got[2], want[2]) and torch.equal(got[3], want[3]) and got[4] == want[4]
    assert torch.isfinite(policy.select_action(batch)).all()


def test_errors_name_the_key(dataset):
    cfg, policy, pre, post = build(dataset)
    policy.eval()
    good = pre(first_batch(dataset, 2))

    bad = dict(good)
    del bad[schema.depth_key("wrist")]
    with pytest.raises(KeyError, match="observation.images.wrist_depth"):
        policy.select_action(bad)
    bad = dict(good)
    bad[schema.depth_key("front")] = bad[schema.depth_key("front")][..., :64]
    with pytest.raises(ValueError, match="observation.images.front_depth.*same size"):
        policy.select_action(bad)
    bad = dict(good)
    bad[schema.intrinsics_key("left_shoulder")] = torch.zeros(2, 8)
    with pytest.raises(ValueError, match="observation.left_shoulder_intrinsics"):
        policy.select_action(bad)
    bad = dict(good)
    bad[schema.extrinsics_key("front")] = torch.zeros(2, 3, 4)
    with pytest.raises(ValueError, match="observation.front_extrinsics"):
        policy.select_action(bad)
    bad = dict(good)
    del bad["task"]
    with pytest.raises(KeyError, match="task"):
        policy.select_action(bad)
    mm = dict(good)  # depth in millimetres is never guessed: undeclared, it is refused with the unit named
    for cam in schema.CAMERAS:
        mm[schema.depth_key(cam)] = mm[schema.depth_key(cam)] * 1000.0
    with pytest.raises(ValueError, match="depth in another unit than depth_unit='m'"):
        policy.select_action(mm)
    mm[schema.DEPTH_SCALE_KEY] = torch.full((2, 1), 1e-3)  # declared by the batch, as the eval env does
    assert_same_scene(policy, mm, good)
    m_as_mm = dict(good)  # metres declared as millimetres: every point within mm of its camera, refused
    m_as_mm[schema.DEPTH_SCALE_KEY] = torch.full((2, 1), 1e-3)
    with pytest.raises(ValueError, match="median depth over all cameras is 1.* mm with the batch's observation.depth_scale_m"):
        policy.select_action(m_as_mm)
    sky = dict(good)  # a camera that sees only sky reads the far plane (530 m in our world): metres, not mm
    sky[schema.depth_key("wrist")] = torch.full_like(good[schema.depth_key("wrist")], 460.0)
    assert torch.isfinite(policy.select_action(sky)).all()
    half = dict(good)
    half[schema.depth_key("wrist")] = good[schema.depth_key("wrist")].clone()
    half[schema.depth_key("wrist")][..., :80, :] = 300.0  # most of it sky, the rest real
    assert torch.isfinite(policy.select_action(half)).all()
    policy.train()
    bad = dict(good)
    del bad[schema.ACTION_KEY]
    with pytest.raises(KeyError, match="action"):
        policy.forward(bad)


def test_missing_features_are_refused(dataset):
    """A camera without calibration is not fused by default, and refused when named."""
    features = {k: v for k, v in dataset.meta.features.items() if k != schema.extrinsics_key("wrist")}
    from lerobot.utils.feature_utils import dataset_to_policy_features

    policy_features = {k: f for k, f in dataset_to_policy_features(features).items() if k != schema.ACTION_KEY}
    cfg = PerAct3DConfig(**TINY_POLICY)
    cfg.input_features = policy_features
    cfg.validate_features()
    assert cfg.cameras == ["front", "left_shoulder", "right_shoulder"]
    cfg = PerAct3DConfig(**TINY_POLICY, cameras=["front", "wrist"])
    cfg.input_features = policy_features
    with pytest.raises(ValueError, match="observation.wrist_extrinsics"):
        cfg.validate_features()
    cfg = PerAct3DConfig(**TINY_POLICY)
    cfg.input_features = {k: f for k, f in policy_features.items() if "intrinsics" not in k}
    with pytest.raises(ValueError, match="no camera with RGB, depth and calibration"):
        cfg.validate_features()


def test_depth_unit_and_bounds_come_from_the_dataset(dataset):
    """Read in LeRobot's default unit (millimetres), the policy learns so from the metadata and reads the same
    scene; a contradicting --policy.depth_unit is refused; the bounds are the dataset's own."""
    in_mm = LeRobotDataset(dataset.repo_id, root=dataset.root)  # depth_output_unit defaults to "mm"
    cfg_m, policy_m, pre, _ = build(dataset)
    cfg_mm, policy_mm, _, _ = build(in_mm)
    assert (cfg_m.depth_unit, cfg_mm.depth_unit) == ("m", "mm")
    assert cfg_mm.scene_bounds == list(schema.WORKSPACE_BOUNDS)
    policy_mm.load_state_dict(policy_m.state_dict())
    policy_m.eval(), policy_mm.eval()
    batch_m, batch_mm = pre(first_batch(dataset, 2)), pre(first_batch(in_mm, 2))
    assert batch_mm[schema.depth_key("front")].max() > 100  # millimetres reach the policy
    assert_same_scene(policy_mm, batch_mm, batch_m, policy_m)
    with pytest.raises(ValueError, match=r"depth_unit='m' \(from --policy.depth_unit or a checkpoint's config\), but LeRobot's reader returns this dataset's depth in 'mm'"):
        build(in_mm, depth_unit="m")


def _with(good: dict, **changes) -> dict:
    bad = dict(good)
    for key, fn in changes.items():
        bad[key] = fn(good[key].clone()) if isinstance(good[key], torch.Tensor) else fn(good[key])
    return bad


def test_unusable_observations_are_refused(dataset):
    """Observations the policy cannot use get an error naming the key or camera, never a (constant) action."""
    cfg, policy, pre, post = build(dataset)
    policy.eval()
    good = pre(first_batch(dataset, 2))
    assert torch.isfinite(policy.select_action(good)).all()
    d, k, e = schema.depth_key, schema.intrinsics_key, schema.extrinsics_key
    cases = [
        ({d(c): (lambda x: x * float("nan")) for c in schema.CAMERAS}, "no valid depth point inside the workspace"),
        ({d(c): (lambda x: x * 0.0) for c in schema.CAMERAS}, "no valid depth point inside the workspace"),
        ({d(c): (lambda x: -x) for c in schema.CAMERAS}, "no valid depth point inside the workspace"),
        ({e("front"): lambda x: x * 0.0}, "observation.front_extrinsics is not a rigid"),
        ({e("wrist"): lambda x: x * float("nan")}, "observation.wrist_extrinsics holds non-finite"),
        ({k("left_shoulder"): lambda x: x * 0.0}, "observation.left_shoulder_intrinsics is not a pinhole"),
        ({schema.rgb_key("front"): lambda x: x * float("nan")}, "observation.images.front holds non-finite"),
        ({schema.STATE_KEY: lambda x: x * float("nan")}, "observation.state holds non-finite"),
        ({"task": lambda x: None}, "'task' must be an instruction"),
    ]
    for changes, message in cases:
        with pytest.raises(ValueError, match=message):
            policy.select_action(_with(good, **changes))
    # 64x64 images with the 128-px intrinsics: the calibration belongs to another image size
    small = dict(good)
    for cam in schema.CAMERAS:
        small[schema.rgb_key(cam)] = good[schema.rgb_key(cam)][..., ::2, ::2]
        small[d(cam)] = good[d(cam)][..., ::2, ::2]
    with pytest.raises(ValueError, match="principal point.*another image size"):
        policy.select_action(small)
    empty = {key: (v[:0] if isinstance(v, (torch.Tensor, list)) else v) for key, v in good.items()}
    with pytest.raises(ValueError, match="batch size 0"):
        policy.select_action(empty)
    # an env of another world declares its own scene bounds: refused, naming both and the policy's instructions
    here = torch.tensor([cfg.scene_bounds] * 2)
    assert torch.isfinite(policy.select_action({**good, schema.SCENE_BOUNDS_KEY: here})).all()
    elsewhere = here + torch.tensor([0.1, 0.0, 0.0, 0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"the env's world spans scene bounds \[.*, the policy was trained on "
                                         r".*another world \(its instructions: \['open the"):
        policy.select_action({**good, schema.SCENE_BOUNDS_KEY: elsewhere})
    # training refuses the same observations (a NaN loss would otherwise poison the weights)
    policy.train()
    with pytest.raises(ValueError, match="observation.state holds non-finite"):
        policy.forward(_with(good, **{schema.STATE_KEY: lambda x: x * float("nan")}))


def test_checkpoint_loading_is_strict_and_says_not_found(dataset, tmp_path):
    cfg, policy, pre, post = build(dataset)
    policy.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["self_attn_layers"] = cfg.self_attn_layers + 1  # config.json disagrees with the weights
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"does not match its config.json: \d+ weights missing.*layers"):
        PerAct3DPolicy.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="no_such_run/pretrained_model not found"):
        PerAct3DPolicy.from_pretrained(tmp_path / "no_such_run" / "pretrained_model")


def test_model_card_names_the_paper_row_and_eval_command(dataset, monkeypatch):
    """What `--policy.push_to_hub=true` uploads as README.md: LeRobot's card plus ours, rendered offline (only
    the Hub's online YAML validation is skipped)."""
    from huggingface_hub import ModelCard

    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)
    cfg, policy, pre, post = build(dataset, reconstruction="masked")
    card = policy.generate_model_card("local/peract3d_test", "peract3d", None, ["extra"])
    text = str(card)
    assert "Self-Supervised 3D Representation Learning for Robotics" in text
    assert "| 90 | 10 | 20 | 90 | 0 | 80 |" in text  # the paper's masked-reconstruction row of Table I
    assert "lerobot-eval --policy.path=" in text and "--env.type=robosuite_drawer" in text
    assert {"peract3d", "extra", "robotics"} <= set(card.data.tags)


def test_upgraded_legacy_checkpoint_acts_as_before(tmp_path):
    """A checkpoint in the two-channel coarse-head layout (its occupancy row second, the scorer's outputs
    interleaved, a `decoder` field) is refused with the fix named, and after upgrade_checkpoint loads and acts
    exactly as the policy it came from."""
    from lerobot.configs.policies import PreTrainedConfig
    from safetensors.torch import load_file, save_file

    from lerobot_peract3d import upgrade_checkpoint

    torch.manual_seed(0)
    policy = PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY)).eval()
    batch = to_policy_batch([frame(seed=0), frame(box_centre=(0.1, -0.1, 0.95), seed=1)])
    want = policy.select_action(batch)
    folder = tmp_path / "legacy"
    policy.save_pretrained(folder)
    weights = load_file(folder / "model.safetensors")
    head, scorer = "model.coarse_head", "model.coarse_dynamic"
    weights[f"{head}.weight"] = torch.cat([torch.randn_like(weights[f"{head}.weight"]), weights[f"{head}.weight"]])
    weights[f"{head}.bias"] = torch.cat([torch.randn(1), weights[f"{head}.bias"]])
    for name in ("weight", "bias"):
        w = weights[f"{scorer}.{name}"]
        weights[f"{scorer}.{name}"] = torch.stack([torch.randn_like(w), w], 1).flatten(0, 1)  # (2d, ...) interleaved
    save_file(weights, folder / "model.safetensors")
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "decoder": "local"}))
    with pytest.raises(Exception, match="decoder"):
        PreTrainedConfig.from_pretrained(folder)
    assert upgrade_checkpoint.main([str(folder)]) == 0
    assert not upgrade_checkpoint.upgrade(folder)  # already current
    loaded = PerAct3DPolicy.from_pretrained(folder).eval()
    assert torch.equal(loaded.select_action(batch), want)
    query = tmp_path / "query"
    policy.save_pretrained(query)
    (query / "config.json").write_text(json.dumps({**config, "decoder": "query"}))
    with pytest.raises(upgrade_checkpoint.UpgradeError, match="decoder='query'"):
        upgrade_checkpoint.upgrade(query)
