"""``pipkit viz <mode>``: pictures of a sample's GT, of a checkpoint's predictions, its attention and modes,
and a scene as a video."""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipkit.commands.build import build_datamodule
from pipkit.commands.checkpoint import load_checkpoint_model, postprocess_overrides, resolve_ckpt
from pipkit.commands.preflight import check_output_path
from pipkit.errors import ConfigError, PipkitError
from pipkit.validation import check_choice, check_positive_int

VIZ_NEEDS_CKPT = ("pred", "attention", "modes")


def viz(cfg: DictConfig) -> None:
    """``pipkit viz <mode>``: ``sample`` (GT), ``pred``, ``attention``, ``modes``, ``scene``."""
    modes = {"sample": _viz_sample, "pred": _viz_pred, "attention": _viz_attention, "modes": _viz_modes,
             "scene": _viz_scene}
    check_choice("what", cfg.what, modes, error=ConfigError)
    if cfg.what in VIZ_NEEDS_CKPT and not cfg.get("ckpt_path"):
        raise ConfigError(f"pipkit viz {cfg.what} needs a checkpoint: add ckpt_path=PATH")
    modes[cfg.what](cfg)


def _viz_sample(cfg: DictConfig) -> None:
    """``pipkit viz sample``: the GT picture of one sample as a PNG, or of several in one process
    with ``indices=[0,1,2]`` and an ``out`` that holds ``%d`` (one interpreter start, not one each)."""
    from pipkit.viz.gt import render_sample_gt, write_png

    indices = cfg.get("indices")
    if indices is not None:
        if cfg.token:
            raise ConfigError("indices=[...] and token= exclude each other: give a list of indices or one token")
        if not OmegaConf.is_list(indices) or not indices:
            raise ConfigError(f"indices={indices}: expected a non-empty list of sample indices, e.g. indices=[0,1,2]")
        if cfg.out and "%d" not in str(cfg.out):
            raise ConfigError(f"out={cfg.out}: with indices=[...], out must hold %d for the index, "
                              "e.g. out=pics/gt_%d.png")
    if cfg.out:
        check_output_path(cfg.out, "out")
    dataset = _viz_dataset(cfg)  # an unknown split is named there
    wanted = [None] if indices is None else list(indices)
    items = [_sample_position(dataset, cfg, index) for index in wanted]  # every index checked before a file
    for item in items:
        sample = dataset[item]
        if cfg.out:
            out = Path(str(cfg.out).replace("%d", str(item)))
        else:
            out = Path("viz") / f"{cfg.what}_{sample.meta['sample_token']}.png"
        print(write_png(out, render_sample_gt(sample)))


def _viz_predictor(cfg: DictConfig, needs_motion: str | None = None):
    """(model, postprocess config) of ``cfg.ckpt_path``, with the data following its model's
    history length and horizon (so that its batches fit); None without a checkpoint.
    ``needs_motion`` names a command that refuses a model without a motion head."""
    if not cfg.get("ckpt_path"):
        return None
    model, post_cfg, _ = load_checkpoint_model(resolve_ckpt(cfg.ckpt_path, cfg))
    post_cfg = postprocess_overrides(post_cfg, cfg)
    if needs_motion and not model.has_motion:
        raise PipkitError(f"{needs_motion}: the checkpoint's model has no motion head")
    cfg.data.num_history_frames = model.num_history_frames
    cfg.data.history_stride = model.history_stride
    cfg.data.num_future_steps = model.num_future_steps
    return model, post_cfg



def _viz_dataset(cfg: DictConfig):
    dm = build_datamodule(cfg, lightning=False)
    dm.setup()
    if cfg.split not in dm.datasets:
        if cfg.split not in dm.index.splits:
            raise ConfigError(f"split={cfg.split}: no such split; splits: {', '.join(sorted(dm.index.splits))}")
        dm.datasets[cfg.split] = dm._dataset(cfg.split, False)
    return dm.datasets[cfg.split]


def _predict_sample(predictor, sample):
    """(Predictions, PIPOutput) of one sample, CPU, no gradient."""
    import torch

    from pipkit.data.types import collate_samples
    from pipkit.models.postprocess import postprocess

    model, post_cfg = predictor
    batch = collate_samples([sample])
    with torch.no_grad():
        out = model(batch)
        return postprocess(out, batch.meta, **post_cfg)[0], out


def _viz_out(cfg: DictConfig, default_name: str) -> Path:
    return check_output_path(cfg.out, "out") if cfg.out else Path("viz") / default_name


def _viz_pred(cfg: DictConfig) -> None:
    """``pipkit viz pred``: cameras with predicted (bright) and GT (dim) boxes, and the BEV panel."""
    from pipkit.viz.figures import render_prediction
    from pipkit.viz.gt import write_png

    predictor = _viz_predictor(cfg)
    dataset = _viz_dataset(cfg)
    sample = dataset[_sample_position(dataset, cfg)]
    pred, _ = _predict_sample(predictor, sample)
    image = render_prediction(sample, pred, float(cfg.score_threshold), int(cfg.cam_width_px))
    print(write_png(_viz_out(cfg, f"pred_{sample.meta['sample_token']}.png"), image))


def _viz_attention(cfg: DictConfig) -> None:
    """``pipkit viz attention``: one agent's top map elements by motion-map cross-attention."""
    from pipkit.viz.figures import attention_panel
    from pipkit.viz.gt import write_png

    predictor = _viz_predictor(cfg, needs_motion="viz attention")
    model = predictor[0]
    dataset = _viz_dataset(cfg)
    sample = dataset[_sample_position(dataset, cfg)]
    pred, out = _predict_sample(predictor, sample)
    agent = 0 if cfg.agent is None else int(cfg.agent)
    if not 0 <= agent < len(pred.scores):
        raise ConfigError(f"agent={cfg.agent} is out of range: the sample has {len(pred.scores)} predictions")
    query = int(pred.query_index[agent])
    attn = out.motion_map_attn[0, query].numpy()  # (K, N_I)
    mask = out.motion_map_mask[0, query].numpy() if out.motion_map_mask is not None else None
    if model.map_source == "gt" or out.map_pts is None:
        map_pts = sample.gt_map_pts.numpy()
    else:
        map_pts = out.map_pts[-1][0].numpy()
    map_pts, attn = map_pts[: attn.shape[-1]], attn[:, : len(map_pts)]
    mask = mask[: attn.shape[-1]] if mask is not None else None
    image = attention_panel(sample, pred, agent, map_pts, attn, mask, int(cfg.top_k))
    print(write_png(_viz_out(cfg, f"attention_{sample.meta['sample_token']}_agent{agent}.png"), image))


def _viz_modes(cfg: DictConfig) -> None:
    """``pipkit viz modes``: endpoints of each mode query over ``num_samples`` samples, one panel each."""
    from pipkit.viz.figures import mode_endpoints, modes_grid
    from pipkit.viz.gt import write_png

    predictor = _viz_predictor(cfg, needs_motion="viz modes")
    model = predictor[0]
    dataset = _viz_dataset(cfg)
    n = min(check_positive_int("num_samples", cfg.num_samples, error=ConfigError), len(dataset))
    preds = [_predict_sample(predictor, dataset[i])[0] for i in range(n)]
    ends = mode_endpoints(preds, float(cfg.score_threshold), bool(cfg.modes_heading))
    title = (f"mode endpoints in the agent frame: {len(ends)} agents >= {cfg.score_threshold} "
             f"over {n} '{cfg.split}' samples")
    image = modes_grid(ends, model.num_modes, float(cfg.modes_range_m), title=title)
    print(write_png(_viz_out(cfg, f"modes_{cfg.split}.png"), image))


def _viz_scene(cfg: DictConfig) -> None:
    """``pipkit viz scene``: every key frame of a scene (GT, or predictions with ckpt_path) as MP4/GIF."""
    from pipkit.viz.figures import VIDEO_FORMATS, render_prediction, write_video
    from pipkit.viz.gt import render_sample_gt

    fmt = str(cfg.format).lower()
    check_choice("format", fmt, VIDEO_FORMATS, error=ConfigError)
    if fmt == "gif":
        try:
            import PIL  # noqa: F401
        except ImportError:
            raise PipkitError("format=gif needs Pillow: pip install pillow (or use format=mp4)") from None
    predictor = _viz_predictor(cfg)
    dataset = _viz_dataset(cfg)
    scenes = list(dict.fromkeys(rec["scene_name"] for rec in dataset.records))
    if cfg.scene:
        scene = str(cfg.scene)
        if scene not in scenes:
            close = difflib.get_close_matches(scene, scenes, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; scenes: {', '.join(scenes[:10])}"
            raise PipkitError(f"scene={scene}: no such scene in split '{cfg.split}'{hint}")
    else:
        scene = dataset.records[_sample_position(dataset, cfg)]["scene_name"]
    items = sorted((i for i, rec in enumerate(dataset.records) if rec["scene_name"] == scene),
                   key=lambda i: dataset.records[i]["timestamp_us"])
    frames = []
    for i in items:
        sample = dataset[i]
        if predictor is None:
            frames.append(render_sample_gt(sample, int(cfg.cam_width_px)))
        else:
            pred, _ = _predict_sample(predictor, sample)
            frames.append(render_prediction(sample, pred, float(cfg.score_threshold), int(cfg.cam_width_px)))
    out = _viz_out(cfg, f"scene_{scene}.{fmt}")
    if out.suffix.lower() != f".{fmt}":
        raise PipkitError(f"out={out}: format={fmt} wants a path ending in .{fmt}")
    path = write_video(out, frames, float(cfg.fps))
    print(f"{len(frames)} key frames of {scene} -> {path}")



def _sample_position(dataset, cfg: DictConfig, index: Any = None) -> int:
    """The position in ``dataset`` of ``cfg.token``, else of ``index`` (default ``cfg.index``)."""
    if cfg.token:
        tokens = [rec["sample_token"] for rec in dataset.records]
        if cfg.token not in tokens:
            raise PipkitError(f"token={cfg.token}: no such sample in split '{cfg.split}'")
        return tokens.index(cfg.token)
    index = cfg.index if index is None else index
    if isinstance(index, bool) or not isinstance(index, int):
        raise ConfigError(f"index={index}: expected a sample index (an integer)")
    if not 0 <= index < len(dataset):
        raise ConfigError(f"index={index} is out of range: split '{cfg.split}' has {len(dataset)} samples")
    return index

