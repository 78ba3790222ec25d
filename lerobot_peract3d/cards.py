"""What the Hub cards say: the dataset's tags, schema and citation, and the policy's paper, Table I row and eval
command. Rendered by LeRobot's own card templates (`push_to_hub` of the dataset and of the policy)."""

from __future__ import annotations

from lerobot_peract3d import schema

PAPER_TITLE = "Self-Supervised 3D Representation Learning for Robotics"
CITATION_BIBTEX = """@misc{ssl3d_robotics,
  title = {Self-Supervised 3D Representation Learning for Robotics},
  note = {Perceiver-Actor with masked 3D voxel reconstruction (occupancy + RGB)}
}
@inproceedings{shridhar2022peract,
  title = {Perceiver-Actor: A Multi-Task Transformer for Robotic Manipulation},
  author = {Shridhar, Mohit and Manuelli, Lucas and Fox, Dieter},
  booktitle = {Conference on Robot Learning (CoRL)},
  year = {2022}
}"""
DATASET_TAGS = ["peract3d", "rgbd", "depth", "keyframes"]
SOURCE_TAGS = {schema.SOURCE_ROBOSUITE: ["robosuite", "open-drawer"], schema.SOURCE_RLBENCH: ["rlbench"]}

# The paper's Table I (success %, open drawer in RLBench), one row per reconstruction mode, columns in
# schema.CONDITIONS order
PAPER_TABLE_I = {
    "none": ("PerAct", [60, 10, 10, 40, 0, 60]),
    "full": ("w/ Full Reconstruction", [70, 60, 20, 80, 0, 90]),
    "masked": ("w/ Masked Reconstruction", [90, 10, 20, 90, 0, 80]),
}


def dataset_description(meta: dict | None = None) -> str:
    """The schema, as the dataset card's description. `meta`: the dataset's facts (conversion.reader's
    dataset_metadata plus "image_sizes", camera -> (H, W)); default the recorder's."""
    meta = meta or {}
    source = meta.get("source", schema.SOURCE_ROBOSUITE)
    sizes = meta.get("image_sizes") or schema.default_cameras()
    bounds = meta.get("workspace_bounds", list(schema.WORKSPACE_BOUNDS))
    if source == schema.SOURCE_RLBENCH:
        origin = ("RLBench demos as PerAct stores them, imported by peract3d's `conversion.rlbench` (depth decoded "
                  "from RLBench's 24-bit PNGs, PyRep's calibration converted to OpenCV's, PerAct's keyframes).")
        labels = schema.RLBENCH_LABEL_KEYS
    else:
        origin = (f"Scripted drawer-opening demos recorded in robosuite by peract3d's `conversion.record`: a Panda "
                  f"and a three-drawer cabinet, the paper's visual variations ({', '.join(schema.CONDITIONS)}).")
        labels = (schema.CONTROLLER_KEY, *schema.EPISODE_LABEL_KEYS)
    cams = ", ".join(f"{cam} {h}x{w}" for cam, (h, w) in sizes.items())
    return (
        f"{origin}\n\n"
        f"- cameras {cams}: `observation.images.<cam>` RGB and `observation.images.<cam>_depth` metric depth "
        f"(float32 metres, `is_depth_map`, `depth_unit` m);\n"
        f"- `observation.<cam>_intrinsics` (row-major 3x3 pinhole K, pixel (u, v) = (column, row)) and "
        f"`observation.<cam>_extrinsics` (camera-to-world, OpenCV axes, row-major 4x4, metres);\n"
        f"- `{schema.STATE_KEY}`: {', '.join(schema.STATE_NAMES)};\n"
        f"- `{schema.ACTION_KEY}`: the next keyframe, {', '.join(schema.ACTION_NAMES)} (world frame);\n"
        f"- `{schema.IS_KEYFRAME_KEY}`, `{schema.NEXT_KEYFRAME_KEY}`, and {', '.join(labels)}.\n\n"
        f"Workspace (the action feature's `info.scene_bounds`): {tuple(bounds)}. peract3d's policy reads cameras, "
        f"bounds and the depth unit from the dataset: `lerobot-train --policy.type=peract3d --dataset.repo_id=...`."
    )


def dataset_card_kwargs(meta: dict | None = None) -> dict:
    """Keyword arguments for LeRobotDataset.push_to_hub: tags and the card template's fields."""
    source = (meta or {}).get("source", schema.SOURCE_ROBOSUITE)
    return {"tags": DATASET_TAGS + SOURCE_TAGS[source], "dataset_description": dataset_description(meta),
            "paper": PAPER_TITLE, "citation_bibtex": CITATION_BIBTEX}


def model_card_section(config, repo_id: str | None) -> str:
    """Markdown appended to LeRobot's model card: the paper, this config's Table I row, how to evaluate."""
    row, paper = PAPER_TABLE_I[config.reconstruction]
    cells = " | ".join(str(v) for v in paper)
    path = repo_id or "<this repo id or a local pretrained_model folder>"
    return "\n".join([
        "", "## peract3d", "",
        f"A PerAct-style voxel policy ({config.voxel_size}^3 grid, {config.patch_size}^3 patches, "
        f"{config.num_latents} x {config.latent_dim} latents, local translation decoder) trained with "
        f"reconstruction=`{config.reconstruction}`, after *{PAPER_TITLE}*.", "",
        f"The paper's Table I row for this configuration ({row}, success % on RLBench's open drawer):", "",
        "| " + " | ".join(schema.CONDITIONS) + " |", "|" + "---|" * len(schema.CONDITIONS), f"| {cells} |", "",
        "Evaluate it in peract3d's robosuite world, keyframe by keyframe, on any condition:", "",
        "```bash",
        f"lerobot-eval --policy.path={path} --env.type=robosuite_drawer --env.task=open_drawer \\",
        "    --eval.n_episodes=25 --eval.batch_size=1 --policy.device=cpu",
        "```", "", "```bibtex", CITATION_BIBTEX, "```", "",
    ])
