"""``pipkit bench``: per-stage inference latency and throughput of a config (see :mod:`pipkit.bench`)."""

from __future__ import annotations

from omegaconf import DictConfig

from pipkit.commands.checkpoint import load_checkpoint_model, postprocess_overrides, resolve_ckpt
from pipkit.commands.common import container, task_overrides, write_json_atomic
from pipkit.commands.preflight import check_output_path, check_overrides_match_checkpoint
from pipkit.errors import ConfigError
from pipkit.validation import check_bool


def bench(cfg: DictConfig) -> None:
    """``pipkit bench``: per-stage inference latency and throughput of the config on this device;
    a rich table on stdout and ``out`` (JSON)."""
    import torch
    from rich.console import Console

    from pipkit import bench as B
    from pipkit.models.pip import PIP

    out = check_output_path(cfg.out, "out")
    streaming = check_bool("streaming", cfg.get("streaming", True), error=ConfigError)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    device = B.resolve_device(str(cfg.device))
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)
    if ckpt:
        model, post_cfg, hparams = load_checkpoint_model(ckpt)
        check_overrides_match_checkpoint(hparams, cfg, ckpt)
    else:
        model = PIP(**container(cfg.model)).eval()
        post_cfg = postprocess_overrides({}, cfg)
    model = model.to(device)
    batch = B.synthetic_batch(tuple(cfg.data.image_size), model.num_history_frames, model.num_cameras,
                              int(cfg.batch_size), device, seed=int(cfg.seed))
    result = B.run_bench(model, batch, post_cfg, device, int(cfg.repeats), int(cfg.warmup), streaming=streaming)
    overrides = task_overrides()
    result.info = {"overrides": overrides, "ckpt_path": ckpt, "repeats": int(cfg.repeats),
                   "warmup": int(cfg.warmup), **result.info, **B.environment(model, batch, device)}
    Console(width=140).print(B.rich_table(result, title=f"pipkit bench {' '.join(overrides)}".strip()))
    write_json_atomic(out, result.to_dict())
    print(f"bench -> {out}")
