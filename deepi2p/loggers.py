"""A wandb logger that never hangs without a network.

Runs of an ablation share one dashboard through ``project`` / ``group`` /
``tags`` / ``job_type`` from the config. With no API key configured it logs
offline (``wandb sync`` uploads later); ``WANDB_MODE`` from the environment
always wins (``disabled`` in the tests).
"""

from __future__ import annotations

import netrc
import os
from pathlib import Path

from lightning.pytorch.loggers import WandbLogger as _LightningWandbLogger


def wandb_api_key_configured() -> bool:
    """True when ``WANDB_API_KEY`` is set or ``~/.netrc`` holds a wandb entry."""
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        hosts = netrc.netrc(Path.home() / ".netrc").hosts
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False
    return any("wandb" in host for host in hosts)


class WandbLogger(_LightningWandbLogger):
    """Lightning's WandbLogger, offline unless an API key is configured.

    Args:
        project: wandb project: one dashboard for runs that belong together.
        group: groups the runs of one ablation (e.g. ``kitti-attention``).
        tags: free tags (dataset, component names).
        job_type: ``train``, ``eval``, ...
        save_dir: where wandb writes its files (the run folder by default).
        offline: force offline (True) or online (False); None picks offline when
            no API key is configured. ``WANDB_MODE`` overrides both.
        name: the run's display name.
    """

    def __init__(
        self,
        project: str = "deepi2p",
        group: str | None = None,
        tags: list[str] | None = None,
        job_type: str = "train",
        save_dir: str = "runs",
        offline: bool | None = None,
        name: str | None = None,
        log_model: bool = False,
    ) -> None:
        if os.environ.get("WANDB_MODE"):
            # Lightning's offline=True would overwrite WANDB_MODE (with "dryrun");
            # the environment decides instead ("disabled", "offline", "online").
            offline = False
        elif offline is None:
            offline = not wandb_api_key_configured()
        # the service process must not wait on a network that is not there
        os.environ.setdefault("WANDB_INIT_TIMEOUT", "30")
        Path(save_dir).mkdir(parents=True, exist_ok=True)
        super().__init__(
            project=project,
            group=group,
            tags=tags,
            job_type=job_type,
            save_dir=save_dir,
            offline=offline,
            name=name,
            log_model=log_model,
        )
        # Lightning passes anonymous=None, which recent wandb (0.31) reads as set and
        # answers with a deprecation warning on every run; it has no effect.
        self._wandb_init.pop("anonymous", None)
