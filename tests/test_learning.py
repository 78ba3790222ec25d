"""The policy learns on real recorded demos: LeRobotDataset -> PerAct3DPolicy.forward -> AdamW, own short loop.

Data: the session's 2 real expert demos (conftest.recorded_dataset), read by LeRobotDataset in metres. Each
demo is cut into keyframe segments (frames that share one next keyframe, i.e. one action target). Training
frames: the first and the middle frame of every segment (~22 frames, ~12 distinct targets). Held-out frames:
the frames at 1/4 and 3/4 of every segment (never trained on), for reconstruction only.

Size: the paper's workspace bounds and 5^3 patches, but a 50^3 grid (2 cm voxels, 1000 patches) instead of
100^3 and a smaller PerceiverIO (32 latents x 64, 2 self-attention layers), so the fit takes ~1 minute on one
thread (40-55 s measured). Augmentation and dropout are off: this tests that the objectives can be fitted on real scenes.

Asserted after training (each on every training frame):
- translation (select_action's voxel centre vs the target) within 2 voxels (4 cm), rotation within 2 bins
  (10 deg) on each euler axis (measured: 0.59-0.61 voxels and 1 bin at most); gripper state above the
  majority-class rate (it learns slowest, from pooled features: measured 22/22, and 23/26 on a longer recording);
- occupancy F1 over all 50^3 voxels of the held-out frames (p(voxel) > 0.5, PerAct3DPolicy.reconstruct) above
  an absolute floor and well above its value at initialization (which predicts nothing: F1 ~ 0).
"""

import time

import numpy as np
import torch

from tiny_configs import RECORDED_REPO

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_peract3d import schema
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

GRID = 50
STEPS = 120
LEARNING_POLICY = dict(device="cpu", voxel_size=GRID, patch_size=5, token_dim=64, num_latents=32, latent_dim=64,
                       self_attn_layers=2, self_heads=4, self_dim_head=32, cross_dim_head=64, decoder_dim_head=32,
                       head_hidden_dim=128, reconstruction="full", augment=False, input_dropout=0.0,
                       attn_dropout=0.0, inference_shifts=1, translation_window_cm=0.0)  # the argmax voxel's centre
# measured on seeds 8, 9 (1 thread): F1 0.002 at init -> 0.776 after 120 steps (0.767 on an earlier, longer recording)
F1_FLOOR = 0.6
F1_GAIN = 0.5


def split_frames(ds: LeRobotDataset) -> tuple[list[int], list[int]]:
    """(training frames, held-out frames) as dataset indices, from the keyframe segments of each episode."""
    ep = np.asarray(ds.hf_dataset["episode_index"]).ravel()
    nxt = np.asarray(ds.hf_dataset[schema.NEXT_KEYFRAME_KEY]).ravel()
    train, held = [], []
    for key in sorted(set(zip(ep.tolist(), nxt.tolist()))):
        seg = np.nonzero((ep == key[0]) & (nxt == key[1]))[0]
        if len(seg) < 4:  # too short to hold out frames from
            train.append(int(seg[0]))
            continue
        train += [int(seg[0]), int(seg[len(seg) // 2])]
        held += [int(seg[len(seg) // 4]), int(seg[3 * len(seg) // 4])]
    return train, held


def collate(ds: LeRobotDataset, indices: list[int]) -> dict:
    return torch.utils.data.default_collate([ds[i] for i in indices])


def occupancy_f1(policy: PerAct3DPolicy, batch: dict) -> float:
    rec = policy.reconstruct(batch)
    pred = rec.occupancy > 0.5  # (B, G^3) patch-major
    true = rec.voxels.occupancy.flatten(1)  # (B, G^3) patch-major
    tp = (pred & true).sum().item()
    return 2 * tp / max(pred.sum().item() + true.sum().item(), 1)


def rotation_bin_error(policy: PerAct3DPolicy, action: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    nb = policy.codec.num_rotation_bins
    d = (policy.codec.encode(action).rotation - policy.codec.encode(target).rotation).abs()
    return torch.minimum(d, nb - d)  # (B, 3) circular bin distance


def test_learns_actions_and_reconstruction_on_recorded_demos(recorded_dataset):
    ds = LeRobotDataset(RECORDED_REPO, root=recorded_dataset, depth_output_unit="m")
    train_idx, held_idx = split_frames(ds)
    assert len(train_idx) >= 16 and len(held_idx) >= 12 and not set(train_idx) & set(held_idx)
    train, held = collate(ds, train_idx), collate(ds, held_idx)

    torch.manual_seed(0)
    policy = PerAct3DPolicy(PerAct3DConfig(**LEARNING_POLICY))
    policy.eval()
    f1_init = occupancy_f1(policy, held)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3, weight_decay=1e-6)
    t0 = time.perf_counter()
    policy.train()
    for step in range(STEPS):
        loss, info = policy(train)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    train_s = time.perf_counter() - t0

    policy.eval()
    action = policy.select_action(train)
    target = train[schema.ACTION_KEY]
    voxel_m = (policy.codec.grid_origin_and_voxel("cpu")[1]).float()
    trans_err = ((action[:, :3] - target[:, :3]) / voxel_m).norm(dim=-1)  # voxels
    rot_err = rotation_bin_error(policy, action, target)
    f1 = occupancy_f1(policy, held)
    report = (f"{len(train_idx)} train / {len(held_idx)} held-out frames, {STEPS} steps in {train_s:.0f} s; "
              f"translation error (voxels) max {trans_err.max():.2f} mean {trans_err.mean():.2f}; rotation error "
              f"(bins) max {int(rot_err.max())}; held-out occupancy F1 {f1_init:.3f} -> {f1:.3f}; last {info}")
    print(report)
    assert (trans_err < 2).all(), report
    assert (rot_err < 2).all(), report
    majority = max(float(target[:, 7].mean()), 1 - float(target[:, 7].mean()))
    assert float((action[:, 7] == target[:, 7]).float().mean()) > majority, report
    assert f1 > F1_FLOOR and f1 > f1_init + F1_GAIN, report
