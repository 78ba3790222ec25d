"""Small sizes shared by the tests, so they run in minutes on 2 cores: model configs and the recorded dataset."""

from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.network import NetworkConfig

RECORDED_REPO = "local/test_recorded"
RECORDED_SEEDS = (8, 9)  # a middle-drawer and a top-drawer episode of open_drawer (conftest.recorded_dataset)

# one pass and the argmax voxel at inference (the recipe runs 3 copies with a 6 cm window): a third of the cost,
# and exact comparisons between inputs that differ by float rounding; the tests of those options set them
TINY_POLICY = dict(device="cpu", voxel_size=40, patch_size=5, num_latents=16, latent_dim=32, token_dim=32,
                   self_attn_layers=2, self_heads=4, self_dim_head=16, cross_dim_head=32, decoder_dim_head=16,
                   head_hidden_dim=64, inference_shifts=1, translation_window_cm=0.0)


def tiny_network_config(**overrides) -> NetworkConfig:
    """A 20^3 grid (64 patches) network for the network-level tests."""
    cfg = PerAct3DConfig(**{**dict(device="cpu", voxel_size=20, patch_size=5, token_dim=32, num_latents=8,
                                   latent_dim=32, self_attn_layers=1, self_heads=2, self_dim_head=16,
                                   decoder_dim_head=16, head_hidden_dim=32), **overrides})
    return NetworkConfig.from_policy_config(cfg, rotation_bins=72)
