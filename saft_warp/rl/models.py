"""Which reward model a run uses and how it is built: the ``--vlm`` name resolved (``auto``: LAION ViT-B-16 when
its weights are on disk, else the embedded saft-tiny), the task's prompts, LoRA on, the run's seed.

Evaluation and the experiments build reward models through these same two functions, so that a checkpoint's
adapters always load into the model they were trained on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from saft_warp import envs
from saft_warp.vlm import load_reward_model, tiny
from saft_warp.vlm.openclip import cached_weights_file

#: The backbone ``--vlm auto`` prefers, when its weights are on disk.
PAPER_BACKBONE = ("ViT-B-16", "laion2b_s34b_b88k")
#: The paper's adapter learning rate (Adam, ViT-B-16), the default of every backbone without its own entry.
PAPER_ADAPTER_LR = 1e-6
#: Adapter learning rates per backbone (the name before any ':tag') and task. saft-tiny is ~20x smaller than
#: ViT-B-16 and its rewards move little at 1e-6 within a run's budget. Every task's value comes from the sweep on
#: seeds 100 and 101, which are never reported (``python -m saft_warp.experiments sweep --quick --vlm saft-tiny``,
#: on 2 CPU cores; the largest mean EPIC reduction of 1e-6..1e-3): CartPole's and MountainCar's in
#: results/cpu/sweep/, Reach's and ReposeCube's in results/cpu/sweep-reach-repose/ (there 1e-4 had been chosen a
#: priori before the sweep ran, and the sweep kept it; 1e-3 makes both worse).
ADAPTER_LR: dict[str, dict[str, float]] = {
    tiny.SAFT_TINY: {"cartpole": 1e-4, "mountaincar": 1e-3, "reach": 1e-4, "repose": 1e-4},
}


def split_vlm_name(name: str) -> tuple[str, str | None]:
    """'ViT-B-16:laion2b_s34b_b88k' -> (architecture, tag); names without a tag (or hf-hub:...) pass through."""
    if name.startswith("hf-hub:") or ":" not in name or Path(name).exists():
        return name, None
    arch, tag = name.rsplit(":", 1)
    return arch, tag or None


def default_vlm(vlm: str, vlm_checkpoint: str | None = None) -> str:
    """``vlm`` itself, or for ``auto``: LAION ViT-B-16 if its weights are on disk (or a checkpoint is given),
    else the embedded saft-tiny model that ships in assets/vlm/."""
    if vlm != "auto":
        return vlm
    arch, tag = PAPER_BACKBONE
    if vlm_checkpoint:
        return arch
    found, looked = cached_weights_file(arch, tag)
    if found:
        return f"{arch}:{tag}"
    if tiny.weights_available():
        return tiny.SAFT_TINY
    raise ValueError(
        f"no reward model on disk: the {arch} {tag} weights are not cached (looked in {', '.join(looked)}) and "
        f"the embedded model ({tiny.default_weights_file()}) is missing; pass --vlm NAME --vlm-checkpoint FILE"
    )


#: Pretraining learning rates per backbone (the operating point; the paper's 1e-6 otherwise). saft-tiny's is chosen
#: a priori, not tuned: at 1e-6 its pretraining loss does not fall within the tasks' budgets.
PRETRAIN_LR: dict[str, float] = {tiny.SAFT_TINY: 1e-4}
#: SAFT budgets (PPO iterations, one adapter update each) per backbone and task, where they differ from the
#: experiment size's (none yet: every backbone runs the size's budget).
SAFT_BUDGET: dict[str, dict[str, int]] = {}


def saft_budget(vlm: str, task: str) -> int | None:
    """The SAFT budget of a backbone on a task (:data:`SAFT_BUDGET`), None for the experiment size's own."""
    return SAFT_BUDGET.get(split_vlm_name(default_vlm(vlm) if vlm == "auto" else vlm)[0], {}).get(task)


def pretrain_lr(vlm: str) -> float:
    """The pretraining learning rate of a backbone (:data:`PRETRAIN_LR`, else the paper's 1e-6)."""
    return PRETRAIN_LR.get(split_vlm_name(vlm)[0], PAPER_ADAPTER_LR)


def adapter_lr(vlm: str, task: str) -> float:
    """The default adapter learning rate of a backbone on a task (:data:`ADAPTER_LR`, else the paper's 1e-6)."""
    return ADAPTER_LR.get(split_vlm_name(vlm)[0], {}).get(task, PAPER_ADAPTER_LR)


def build_reward_model(task: str, vlm: str, vlm_checkpoint: str | None, alpha: float, seed: int, device: str) -> Any:
    """The reward model of a run on ``task``: backbone ``vlm`` (resolved), the task's prompts, LoRA adapters."""
    task_cfg = envs.task_config(task)
    arch, tag = split_vlm_name(default_vlm(vlm, vlm_checkpoint))
    return load_reward_model(arch, pretrained=tag, device=device, goal=task_cfg.goal_prompt,
                             baseline=task_cfg.baseline_prompt, alpha=alpha, checkpoint=vlm_checkpoint, lora=True,
                             seed=seed)
