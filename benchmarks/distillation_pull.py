"""How hard the teacher's distillation pulls on a trained model, and where: per-term gradient norms by stage.

    python benchmarks/distillation_pull.py SWEEP_DIR/full/seed0/checkpoints/last.ckpt \\
        SWEEP_DIR/t3_coexistence/seed0/checkpoints/last.ckpt --batches 4

For each training checkpoint (teacher weights included: the training run's ``last.ckpt``, not an export),
the model runs its training step on the first ``--batches`` training batches of its own data (training
mode, seed 0), with the warm-ups over (``teacher.warmup_steps`` and ``hinge.pose_warmup_steps`` set to 0:
outside a trainer the step counter is 0). For every loss term separately the gradient is taken over each
stage's parameters (image encoder, point encoder, coarse matcher, refinement, hinge) and its L2 norm
reported, times the term's loss weight (what enters the summed loss). Beside the norms, the cosine between
the weighted distillation gradient and the weighted sum of the matching terms' gradients on the image
encoder (the features the distillation is meant to shape): near 0, the two pull in unrelated directions.

Adam normalizes the summed gradient per parameter, so a term an order of magnitude below the others barely
steers a stage. Under ``coupling: full`` the distillation also reaches the hinge through the estimated pose's
geometry; under ``uncoupled`` (``t3_coexistence``) the teacher reads a detached pose, so the hinge's
distillation norm is 0 there. Writes ``benchmarks/results/distillation_pull.{json,md}`` (one record per
checkpoint, replaced on rerun).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    ROOT,
    add_allow_dirty,
    append_record,
    machine_info,
    markdown_table,
    require_committed_code,
)

OUT_DIR = ROOT / "benchmarks" / "results"
STAGES = ("image_backbone", "point_backbone", "coarse", "refinement", "hinge")
MATCHING_TERMS = ("coarse", "fine", "fine_desc")
"""The matching losses the distillation's direction is compared with."""
NO_WARMUP = {"teacher": {"warmup_steps": 0}, "hinge": {"pose_warmup_steps": 0}}


def _norm(grads: list[Any]) -> float:
    return float(sum(float((g**2).sum()) for g in grads if g is not None) ** 0.5)


def _flat(grads: list[Any], params: list[Any]) -> Any:
    import torch

    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params)])


def measure(ckpt: Path, batches: int) -> dict[str, Any]:
    """Per term and stage, the mean weighted gradient norm over ``batches``; the distillation-matching cosine."""
    import lightning as L
    import torch
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from dmm_align.tasks import load_model_from_checkpoint

    model = load_model_from_checkpoint(ckpt, model_override=NO_WARMUP)
    cfg = OmegaConf.create(model.run_config)
    weights = {str(k): float(v) for k, v in cfg.model.loss_weights.items()}
    L.seed_everything(0, workers=True, verbose=False)
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("fit")
    model.train()
    params = {name: [p for p in getattr(model, name).parameters() if p.requires_grad] for name in STAGES}
    params = {name: stage_params for name, stage_params in params.items() if stage_params}  # a stage may be absent
    norms: dict[str, dict[str, list[float]]] = {}
    cosines: list[float] = []
    loader = iter(datamodule.train_dataloader())
    for _ in range(batches):
        terms = model.model_step(next(loader), "train").loss_terms
        image_grads: dict[str, Any] = {}
        for name, value in terms.items():
            if not value.requires_grad:
                continue
            weight = weights.get(name, 1.0)
            for stage, stage_params in params.items():
                grads = torch.autograd.grad(value, stage_params, retain_graph=True, allow_unused=True)
                norms.setdefault(name, {}).setdefault(stage, []).append(weight * _norm(list(grads)))
                if stage == "image_backbone":
                    image_grads[name] = weight * _flat(list(grads), stage_params)
        matching = [image_grads[t] for t in MATCHING_TERMS if t in image_grads]
        if "distill" in image_grads and matching:
            cosines.append(float(torch.nn.functional.cosine_similarity(image_grads["distill"], sum(matching), dim=0)))
    return {
        "checkpoint": str(ckpt),
        "row": str(cfg.model.get("name", "")),
        "seed": cfg.get("seed"),
        "coupling": str(cfg.model.coupling["_target_"]).rsplit(".", 1)[-1],
        "teacher": str(cfg.model.teacher["_target_"]).rsplit(".", 1)[-1],
        "batches": batches,
        "loss_weights": weights,
        "norms": {name: {stage: statistics.fmean(v) for stage, v in by_stage.items()} for name, by_stage in norms.items()},
        "distill_matching_cosine": statistics.fmean(cosines) if cosines else None,
        "cosines": cosines,
    }


def markdown(records: list[dict[str, Any]]) -> str:
    lines = [
        "# Where the distillation pulls", "",
        ("`python benchmarks/distillation_pull.py CKPT ... --batches N` (its docstring). Each cell: the L2 norm "
        "of the term's gradient over the stage's parameters times its loss weight, mean over the batches; "
        "`cos`: the cosine between the weighted distillation gradient and the weighted matching terms' "
        f"({', '.join(MATCHING_TERMS)}) gradient on the image encoder."), "",
    ]
    for record in records:
        terms = list(record["norms"])
        lines += [
            f"## `{record['checkpoint']}`", "",
            f"row `{record['row']}`, seed {record['seed']}, coupling {record['coupling']}, teacher "
            f"{record['teacher']}, {record['batches']} batches; cos "
            + ("-" if record["distill_matching_cosine"] is None else f"{record['distill_matching_cosine']:+.3f}")
            + f"; {record['machine']}; commit {record['git_commit']}.", "",
            markdown_table(["stage", *terms],
                           [[stage, *(f"{record['norms'][t].get(stage, 0.0):.3g}" for t in terms)] for stage in STAGES]),
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", type=Path, help="training checkpoints (with their teacher)")
    parser.add_argument("--batches", type=int, default=4, help="training batches per checkpoint")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="where distillation_pull.{json,md} go")
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    for ckpt in args.checkpoints:
        if not ckpt.is_file():
            parser.error(f"{ckpt}: no such checkpoint")
    if args.batches < 1:
        parser.error("--batches must be at least 1")
    commit = require_committed_code(args.allow_dirty, [args.out / "distillation_pull.json"], "--out DIR")
    import torch

    torch.set_num_threads(args.threads)
    records: list[dict[str, Any]] = []
    for ckpt in args.checkpoints:
        record = {**measure(ckpt, args.batches), "machine": machine_info(), "git_commit": commit}
        records = append_record(args.out / "distillation_pull.json", record,
                                lambda r, path=str(ckpt): r.get("checkpoint") == path)
        print(f"{ckpt}: cos {record['distill_matching_cosine']}", flush=True)
    (args.out / "distillation_pull.md").write_text(markdown(records))
    print(markdown(records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
