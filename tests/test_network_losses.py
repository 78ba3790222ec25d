"""Network shapes, losses (finite, consistent with their definitions) and a tiny overfit."""


import pytest
import torch
import torch.nn.functional as F

from synthetic_scene import frame, to_policy_batch

from lerobot_peract3d import schema
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.decoding import full_translation_log_probs
from lerobot_peract3d.losses import (
    suggest_occupancy_weights, translation_loss, weighted_bce, rgb_loss,
)
from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
from lerobot_peract3d.network import LocalDecoder, NetworkInput, PerAct3DNetwork
from lerobot_peract3d.text import tokenize
from lerobot_peract3d.observation import batch_to_points
from lerobot_peract3d.voxelizer import CONTENT_CHANNELS, Voxelizer, patch_major_to_ijk, raster_to_patch_major
from tiny_configs import TINY_POLICY, tiny_network_config


def tiny_policy(**kw) -> PerAct3DPolicy:
    torch.manual_seed(0)
    return PerAct3DPolicy(PerAct3DConfig(**{**TINY_POLICY, **kw}))


def test_network_shapes():
    cfg = tiny_network_config()
    net = PerAct3DNetwork(cfg)
    vox = Voxelizer((0, 0, 0, 1, 1, 1), 20, 5)(torch.rand(3, 300, 3), torch.rand(3, 300, 3) * 2 - 1)
    v = vox.patch_id.numel()
    hidden = torch.zeros(3, 64, dtype=torch.bool)
    hidden[1, ::2] = True
    visible = ~hidden[vox.patch_sample, vox.patch_id]
    x = NetworkInput(vox.patch_features, vox.patch_sample, vox.patch_id, visible, hidden, torch.zeros(3, 4),
                     ["a", "b c", ""])
    out = net(x, offset_patch=torch.tensor([0, 5, 63]), occupancy=True, recon_rows=torch.arange(v))
    assert out.translation_patch.shape == (3, 64) and out.translation_offset.shape == (3, 125)
    assert out.occupancy_patch.shape == (3, 64) and out.occupancy_voxel.shape == (v, 125)
    assert out.rgb.shape == (v, 125, 3) and out.rgb.abs().max() < 1
    assert out.rotation.shape == (3, 3, 72) and out.gripper.shape == (3, 2) and out.collision.shape == (3, 2)
    assert net(x).occupancy_patch is None  # patch occupancy only when asked for
    full = net(x)  # inference layout: offsets at every patch, a distribution over all 8000 voxels
    lp = full_translation_log_probs(full)
    assert lp.shape == (3, 20**3)
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(3))


def test_patch_embedding_of_the_stored_channels_equals_peracts_on_all_ten():
    """The voxelizer stores 7 channels; embed_patches applies the index coordinates' term in closed form. Values
    and weight gradients must equal PerAct's linear patch embedding of the 10 channels written out per voxel."""
    torch.manual_seed(0)
    net = PerAct3DNetwork(tiny_network_config())
    vox = Voxelizer((0, 0, 0, 1, 1, 1), 20, 5)(torch.rand(2, 400, 3), torch.rand(2, 400, 3) * 2 - 1)
    ids = vox.patch_id[:, None] * 125 + torch.arange(125)  # (V, p^3) patch-major voxel ids
    ijk = patch_major_to_ijk(ids.flatten(), 20, 5).reshape(-1, 125, 3)
    all_ten = torch.cat([vox.patch_features, (ijk + 0.5) / 10 - 1], -1)  # (V, p^3, 10): centres in (-1, 1)
    assert all_ten.shape[-1] == 10 and vox.patch_id.unique().numel() > 20
    target = torch.randn(vox.patch_id.numel(), net.cfg.token_dim)
    grads = []
    for out in (net.patch_embed(all_ten.flatten(1)), net.embed_patches(vox.patch_features, vox.patch_id)):
        net.zero_grad()
        (out * target).sum().backward()
        grads.append((out.detach(), net.patch_embed.weight.grad.clone(), net.patch_embed.bias.grad.clone()))
    for want, got in zip(grads[0], grads[1]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_translation_loss_is_ce_over_all_voxels():
    torch.manual_seed(0)
    patch, offset = torch.randn(2, 8), torch.randn(2, 8, 125)
    target = torch.tensor([3 * 125 + 17, 7 * 125 + 0])
    joint = (patch.log_softmax(-1)[..., None] + offset.log_softmax(-1)).flatten(1)  # (2, 1000)
    ours = translation_loss(patch, offset[torch.arange(2), target // 125], target // 125, target % 125)
    torch.testing.assert_close(ours, F.nll_loss(joint, target))


def test_weighted_bce_and_rgb():
    logits, target, w = torch.randn(50), torch.rand(50) > 0.8, 0.9
    p = torch.sigmoid(logits)
    per = -(w * target * torch.log(p) + (1 - w) * (~target) * torch.log(1 - p))
    weights = torch.where(target, w, 1 - w)
    torch.testing.assert_close(weighted_bce(logits, target, w), per.sum() / weights.sum())
    assert weighted_bce(torch.zeros(0), torch.zeros(0, dtype=torch.bool), w) == 0
    occ = torch.tensor([True, False, True])
    pred, tgt = torch.zeros(3, 3), torch.ones(3, 3)
    assert rgb_loss(pred, tgt, occ, 0.5) == pytest.approx(0.5 * 3)  # squared error summed over channels
    assert rgb_loss(pred, tgt, torch.zeros(3, dtype=torch.bool), 0.5) == 0
    assert suggest_occupancy_weights(torch.tensor([True, False, False, False]), occ) == (0.75, pytest.approx(1 / 3))


def test_text_tokens_tell_drawers_apart():
    ids, mask = tokenize([schema.instruction("top"), schema.instruction("bottom"), "Open the TOP drawer!"])
    assert not torch.equal(ids[0], ids[1]) and torch.equal(ids[0], ids[2])
    assert mask.sum(1).tolist() == [4, 4, 4]


@pytest.mark.parametrize("reconstruction", ["none", "full", "masked"])
def test_empty_cloud_is_refused_and_losses_stay_finite_on_an_empty_grid(reconstruction):
    """A sample without one valid point is refused by the policy (it would act on nothing). Below that check the
    network and losses stay finite on a sample with an empty grid (what a fully masked sample is)."""
    policy = tiny_policy(reconstruction=reconstruction)
    policy.train()
    batch = to_policy_batch([frame(seed=0), frame(seed=1)])
    for cam in schema.CAMERAS:  # second sample: every depth invalid
        batch[schema.depth_key(cam)][1] = float("nan")
    with pytest.raises(ValueError, match="sample 1 has no valid depth point inside the workspace"):
        policy(batch)
    with pytest.raises(ValueError, match="sample 1 has no valid depth point inside the workspace"):
        policy.eval().select_action(batch)

    policy.train()
    good = to_policy_batch([frame(seed=0), frame(seed=1)])
    obs = batch_to_points(good, policy.config)
    vox = policy.voxelizer(obs.points, obs.colors, obs.valid & (torch.arange(2)[:, None] == 0))  # sample 1 empty
    assert vox.patch_occupied[1].sum() == 0
    tg = policy.codec.encode(good[schema.ACTION_KEY])
    p3 = policy.config.patch_size**3
    target = raster_to_patch_major(tg.voxel, vox.grid, vox.patch)
    rows = torch.arange(vox.patch_id.numel())
    out = policy.model(NetworkInput(vox.patch_features, vox.patch_sample, vox.patch_id,
                                    torch.ones_like(rows, dtype=torch.bool), None, obs.proprio, obs.tasks),
                       offset_patch=target // p3, occupancy=True, recon_rows=rows)
    loss = translation_loss(out.translation_patch, out.translation_offset, target // p3, target % p3)
    loss = loss + weighted_bce(out.occupancy_patch, vox.patch_occupied, 0.9) + rgb_loss(
        out.rgb, vox.voxel_rgb, vox.voxel_occupied, 0.85)
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_tiny_model_overfits_and_uses_language():
    """Same scene, two instructions, two targets: after a short fit each instruction gets its own target."""
    torch.manual_seed(0)
    policy = tiny_policy(reconstruction="full", augment=False, input_dropout=0.0, attn_dropout=0.0)
    frames = [frame(drawer="top", seed=0), frame(drawer="bottom", seed=0)]
    frames[1][schema.ACTION_KEY] = frames[1][schema.ACTION_KEY].copy()
    frames[1][schema.ACTION_KEY][:3] += (0.15, -0.2, 0.1)
    frames[1][schema.ACTION_KEY][7:] = (1.0, 0.0)
    batch = to_policy_batch(frames)
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    policy.train()
    for _ in range(150):
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    action = policy.select_action(batch)
    voxel = (torch.tensor(schema.WORKSPACE_BOUNDS[3:]) - torch.tensor(schema.WORKSPACE_BOUNDS[:3])) / 40
    err_voxels = ((action[:, :3] - batch[schema.ACTION_KEY][:, :3]) / voxel).norm(dim=-1)
    assert (err_voxels < 2).all(), (err_voxels, info)
    assert torch.equal(action[:, 7:], batch[schema.ACTION_KEY][:, 7:])


def _seeded_net_and_grid(**overrides):
    """A tiny eval-mode network and a random 2-sample grid (64 patches) with about half of them hidden."""
    torch.manual_seed(0)
    net = PerAct3DNetwork(tiny_network_config(**overrides)).eval()
    vox = Voxelizer((0, 0, 0, 1, 1, 1), 20, 5)(torch.rand(2, 400, 3), torch.rand(2, 400, 3) * 2 - 1)
    hidden = torch.rand(2, 64) < 0.5
    visible = ~hidden[vox.patch_sample, vox.patch_id]
    return net, vox, hidden, visible


def test_row_decoding_matches_all_patch_decoding():
    """The training path (offsets at the target patch) and the inference path (every patch, or the top
    patches) agree."""
    net, vox, hidden, visible = _seeded_net_and_grid()
    x = NetworkInput(vox.patch_features, vox.patch_sample, vox.patch_id, visible, hidden, torch.randn(2, 4), ["a b", "c"])
    target = torch.tensor([vox.patch_id[0].item(), 7])  # an occupied patch and (likely) an empty one
    with torch.no_grad():
        rows = net(x, offset_patch=target, occupancy=True, recon_rows=torch.arange(vox.patch_id.numel()))
        full = net(x)
        top = net(x, top_patches=3)
    torch.testing.assert_close(rows.translation_offset, full.translation_offset[torch.arange(2), target])
    torch.testing.assert_close(rows.translation_patch, full.translation_patch)
    # the top-3 candidates are the 3 best patches; their voxels' log-probs are the full distribution's, and
    # best_candidate is the argmax over them (over everything when every patch is a candidate)
    lp = full_translation_log_probs(full)
    assert torch.equal(top.offset_patches, full.translation_patch.topk(3, -1).indices)
    ids = (top.offset_patches[..., None] * 125 + torch.arange(125)).flatten(1)  # (2, 375)
    torch.testing.assert_close(top.candidate_log_probs.flatten(1), lp.gather(1, ids))
    assert torch.equal(ids.gather(1, top.best_candidate[:, None]), ids.gather(1, lp.gather(1, ids).argmax(-1, keepdim=True)))
    every = (full.offset_patches[..., None] * 125 + torch.arange(125)).flatten(1)  # (2, 8000)
    assert torch.equal(every.gather(1, full.best_candidate[:, None])[:, 0], lp.argmax(-1))


def test_patch_occupancy_equals_the_naive_decoder():
    """The factorized occupancy logits equal head(q + attention(q)) + q . dynamic, with q = content + position +
    proprio built explicitly."""
    net, vox, hidden, visible = _seeded_net_and_grid()
    seen = {}
    net.layers[-1].register_forward_hook(lambda m, i, o: seen.__setitem__("z", o))
    net.coarse_dynamic.register_forward_hook(lambda m, i, o: seen.__setitem__("dyn", o))
    proprio = torch.randn(2, 4)
    with torch.no_grad():
        out = net(NetworkInput(vox.patch_features, vox.patch_sample, vox.patch_id, visible, hidden, proprio,
                               ["a b", "c"]), occupancy=True)
        content = torch.where(hidden[..., None], net.mask_token, net.empty_token)
        rows = visible.nonzero().flatten()
        content[vox.patch_sample[rows], vox.patch_id[rows]] = net.embed_patches(vox.patch_features[rows],
                                                                                 vox.patch_id[rows])
        q = content + net.patch_pos + net.proprio_embed(proprio)[:, None]  # (B, P^3, d)
        k, v = net.dec_kv(net.dec_norm_kv(seen["z"])).chunk(2, -1)
        attn = torch.softmax(net.dec_q(q) @ k.transpose(1, 2) / k.shape[-1] ** 0.5, -1)
        y = q + net.dec_out(attn @ v)
        naive = net.coarse_head(y)[..., 0] + (q * seen["dyn"][:, None]).sum(-1) / 32**0.5
    torch.testing.assert_close(out.occupancy_patch, naive, atol=1e-5, rtol=1e-5)


def test_seeded_training_forward_is_deterministic():
    """Augmentation and masking draw from torch's global RNG, which LeRobot seeds: same seed, same loss."""
    policy = tiny_policy()
    policy.train()
    batch = to_policy_batch([frame(seed=0), frame(seed=1)])
    torch.manual_seed(5)
    a = policy(batch)[0]
    torch.manual_seed(5)
    b = policy(batch)[0]
    torch.manual_seed(6)
    c = policy(batch)[0]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_local_decoder_is_shift_equivariant():
    """Shift the local branch's input grids by k whole patches: its logits, features and local features shift by
    k patches, away from the borders (where zero padding sees the shift). FiLM and weights are random."""
    torch.manual_seed(0)
    n, b = 40, 2  # a 40^3 patch grid, so that a +-10 patch interior is far from every border
    cfg = tiny_network_config(voxel_size=5 * n, local_channels=4, local_coarse_channels=6, local_readout_dim=3)
    dec = LocalDecoder(cfg, cond_dim=8).eval()
    torch.nn.init.normal_(dec.film.weight, std=0.3)
    occupied = torch.zeros(b, n, n, n, 1)
    occupied[:, 16:21, 15:19, 17:20] = 1  # an object in the middle
    content = torch.rand(b, n, n, n, 4) * occupied  # the content embedding
    readout = torch.randn(b, n, n, n, 3) * occupied  # a readout narrower than the channels
    flags = torch.cat([occupied, torch.zeros_like(occupied)], -1)
    cond = torch.randn(b, 8)
    shift = (2, 4, -2)  # even along every axis: the half-resolution stage sees whole cells move
    rolled = [torch.roll(x, shift, dims=(1, 2, 3)) for x in (content, readout, flags)]

    def run(c, r, f, patch):
        logits, feats = dec(c.flatten(1, 3), r.flatten(1, 3), f.flatten(1, 3), cond)
        ids = torch.tensor([[(patch[0] * n + patch[1]) * n + patch[2]]]).expand(b, 1)
        local = dec.patch_features(feats, c.flatten(1, 3), ids)[:, 0]
        return logits.reshape(b, n, n, n), feats.reshape(b, n, n, n, -1), local

    near = (18, 14, 21)  # free air next to the object
    logits, feats, local = run(content, readout, flags, near)
    logits_s, feats_s, local_s = run(*rolled, tuple(a + k for a, k in zip(near, shift)))
    inner = (slice(None), slice(10, 28), slice(10, 26), slice(12, 30))
    shifted = (slice(None), slice(12, 30), slice(14, 30), slice(10, 28))
    torch.testing.assert_close(logits_s[shifted], logits[inner], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(feats_s[shifted], feats[inner], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(local_s, local, atol=1e-5, rtol=1e-4)
    assert logits[inner].std() > 1e-4  # the object shows in the logits: not a comparison of constants


def test_local_decoder_equals_its_plain_convolution_stack():
    """The U-Net runs its 1x1x1 stem as a linear map before the grid transpose and its 1x1x1 `up` before the
    nearest upsampling: both identities, checked (outputs and weight gradients) against the stack written out
    as plain convolutions in channel-first order."""
    torch.manual_seed(0)
    n, b = 6, 2
    cfg = tiny_network_config(voxel_size=5 * n, local_channels=4, local_coarse_channels=6)
    dec = LocalDecoder(cfg, cond_dim=8)
    torch.nn.init.normal_(dec.film.weight, std=0.3)
    emb, readout = torch.randn(b, n**3, 4), torch.randn(b, n**3, 4)
    flags, cond = (torch.rand(b, n**3, 2) > 0.5).float(), torch.randn(b, 8)

    def plain() -> torch.Tensor:
        films = iter(dec._films(cond))

        def act(y):
            gamma, beta = next(films)
            return F.gelu(y * (1 + gamma) + beta)

        x = dec.stem(dec.grid(torch.cat([emb, readout, flags], -1)))
        y = act(dec.down(x))
        for conv in dec.mid:
            y = act(conv(y)) + y
        y = x + dec.up(F.interpolate(y, size=x.shape[-3:], mode="nearest"))
        y = act(dec.fine(y)) + y
        return dec.logit(y).flatten(1)

    weights = [dec.stem.weight, dec.up.weight, dec.down.weight]
    expected = plain()
    expected_grads = torch.autograd.grad(expected.square().sum(), weights)
    logits, _ = dec(emb, readout, flags, cond)
    grads = torch.autograd.grad(logits.square().sum(), weights)
    torch.testing.assert_close(logits, expected, atol=1e-5, rtol=1e-4)
    for g, e in zip(grads, expected_grads):
        torch.testing.assert_close(g, e, atol=1e-4, rtol=1e-4)
    assert expected.std() > 1e-3


@pytest.mark.parametrize("scope", ["input", "encoder"])
def test_mask_scope_decides_whether_the_local_decoder_sees_hidden_patches(scope):
    """A hidden patch's content reaches the translation logits with mask_scope "encoder" only."""
    torch.manual_seed(0)
    net = PerAct3DNetwork(tiny_network_config(mask_scope=scope)).eval()
    vox = Voxelizer((0, 0, 0, 1, 1, 1), 20, 5)(torch.rand(1, 400, 3), torch.rand(1, 400, 3) * 2 - 1)
    hidden = torch.zeros(1, 64, dtype=torch.bool)
    hidden[0, vox.patch_id[::2]] = True  # every other occupied patch
    visible = ~hidden[vox.patch_sample, vox.patch_id]
    changed = vox.patch_features.clone()
    changed[~visible, :, CONTENT_CHANNELS] = torch.rand_like(changed[~visible, :, CONTENT_CHANNELS])  # other RGB/occupancy where hidden
    outs = [net(NetworkInput(f, vox.patch_sample, vox.patch_id, visible, hidden, torch.zeros(1, 4), ["open the drawer"]),
                offset_patch=torch.tensor([3])).translation_patch for f in (vox.patch_features, changed)]
    assert torch.equal(outs[0], outs[1]) == (scope == "input")


def test_mask_scope_reconstruction_trains_the_action_on_unmasked_samples_only():
    """With mask_scope "reconstruction" a new gripper target on the masked sample leaves the action losses
    as they were (the unmasked one's changes them); with "input" both samples count."""
    batch = to_policy_batch([frame(seed=0), frame(seed=1)])
    gripper = schema.ACTION_NAMES.index("gripper_open")
    for scope in ("reconstruction", "input"):
        policy = tiny_policy(mask_scope=scope, augment=False, reconstruction="masked").train()

        def gripper_loss(b, policy=policy):
            torch.manual_seed(3)  # the same mask (one of the 2 samples: fraction 0.5) and dropout every call
            return policy(b)[1]["gripper"]

        base = gripper_loss(batch)
        unchanged = []
        for i in range(2):
            b = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
            b[schema.ACTION_KEY][i, gripper] = 1.0 - b[schema.ACTION_KEY][i, gripper]
            unchanged.append(gripper_loss(b) == base)
        assert sum(unchanged) == (1 if scope == "reconstruction" else 0), (scope, unchanged)
    # a batch of one masked sample: the action terms are an exact 0 and the loss still has a graph
    policy = tiny_policy(mask_scope="reconstruction", mask_sample_fraction=1.0, reconstruction="masked").train()
    loss, info = policy(to_policy_batch([frame(seed=0)]))
    assert info["translation"] == 0.0 and info["rotation"] == 0.0 and info["occupancy"] > 0
    loss.backward()


def test_shifted_copies_give_the_median_translation_and_summed_log_probs():
    """inference_shifts=3: select_action runs the three shifted copies as one batch; its translation is the
    coordinate-wise median of the copies' own best voxels (their centres, shifted back), and every other head the
    argmax of the copies' summed log-probabilities. Expected values are computed here from each copy's network
    output alone. Even counts are refused (no single median)."""
    from scipy.spatial.transform import Rotation

    policy = tiny_policy(inference_shifts=3, translation_window_cm=0.0).eval()
    batch = to_policy_batch([frame(seed=0), frame(box_centre=(0.1, -0.1, 0.95), seed=1)])
    got = policy.select_action(batch)  # (2, 9)
    points, colors, valid, proprio, tasks = policy._observation(batch)
    cfg = policy.config
    lo, hi = torch.tensor(cfg.scene_bounds, dtype=torch.float64).view(2, 3)
    edge = (hi - lo) / cfg.voxel_size  # (3,) metres
    half_patch = (edge * cfg.patch_size / 2).float()
    shifts = torch.tensor([[0, 0, 0], [1, 1, 1], [-1, -1, 1]]) * half_patch  # none, then two tetrahedron corners
    xyz, logp = [], {"rotation": 0, "gripper": 0, "collision": 0}
    for d in shifts:  # each copy as its own plain pass
        out = policy._run_network(policy.voxelizer(points + d, colors, valid), None, proprio, tasks,
                                  offset_patch=None, recon=False, top_patches=cfg.inference_patches)
        lp = out.translation_patch.log_softmax(-1).gather(1, out.offset_patches)[..., None] + \
            out.translation_offset.log_softmax(-1)  # (B, K, p^3)
        best = lp.flatten(1).argmax(-1)  # (B,)
        patch = out.offset_patches.gather(1, (best // cfg.patch_size**3)[:, None])[:, 0]
        ijk = patch_major_to_ijk(patch * cfg.patch_size**3 + best % cfg.patch_size**3, cfg.voxel_size, cfg.patch_size)
        xyz.append((lo + (ijk.double() + 0.5) * edge).float() - d)
        for head in logp:
            logp[head] = logp[head] + getattr(out, head).log_softmax(-1)
    xyz = torch.stack(xyz)  # (3, B, 3)
    assert (xyz != xyz[:1]).any(), "the copies agree everywhere: the median is not exercised"
    torch.testing.assert_close(got[:, :3], xyz.median(0).values)
    euler = logp["rotation"].argmax(-1).double().numpy() * cfg.rotation_resolution_deg  # (B, 3) bin centres
    quat = torch.from_numpy(Rotation.from_euler("xyz", euler, degrees=True).as_quat()).float()
    quat = torch.where(quat[:, 3:] < 0, -quat, quat)  # PerAct's sign: w >= 0
    torch.testing.assert_close(got[:, 3:7], quat)
    torch.testing.assert_close(got[:, 7], logp["gripper"].argmax(-1).float())
    torch.testing.assert_close(got[:, 8], logp["collision"].argmax(-1).float())
    for bad in (2, 4):
        with pytest.raises(ValueError, match="inference_shifts must be one of"):
            PerAct3DConfig(inference_shifts=bad)


def test_translation_window_is_the_mean_of_log_p_near_its_argmax():
    """translation_window_cm = r: the translation is the probability-weighted mean position of the voxels within
    r of the most likely one, computed here from the full distribution that reconstruct returns (every patch a
    candidate); r = 0 is that voxel's centre. Radii outside [0, 15] cm are refused."""
    every = (TINY_POLICY["voxel_size"] // TINY_POLICY["patch_size"]) ** 3
    policy = tiny_policy(inference_patches=every, translation_window_cm=6.0).eval()
    batch = to_policy_batch([frame(seed=0), frame(box_centre=(0.1, -0.1, 0.95), seed=1)])
    lp = policy.reconstruct(batch).translation_log_probs  # (B, G^3) patch-major
    g, p = policy.config.voxel_size, policy.config.patch_size
    xyz = policy.codec.voxel_centre(patch_major_to_ijk(torch.arange(g**3), g, p))  # (G^3, 3)
    centre = xyz[lp.argmax(-1)]  # (B, 3)
    near = (xyz[None] - centre[:, None]).norm(dim=-1) <= 0.06 + 1e-6  # (B, G^3)
    prob = lp.exp() * near
    expected = (prob[..., None] * xyz).sum(1) / prob.sum(1, keepdim=True)
    got = policy.select_action(batch)[:, :3]
    torch.testing.assert_close(got, expected)
    # the window's mean is off the argmax voxel's centre here (by 0.3-0.7 mm, an untrained net's flat
    # distribution), by more than assert_close's tolerance: the comparison above tells them apart
    assert ((expected - centre).abs().amax(-1) > 2e-4).all()
    policy.config.translation_window_cm = 0.0
    torch.testing.assert_close(policy.select_action(batch)[:, :3], centre, rtol=0, atol=0)
    for bad in (-1.0, 16.0):
        with pytest.raises(ValueError, match="translation_window_cm must be in"):
            PerAct3DConfig(translation_window_cm=bad)
