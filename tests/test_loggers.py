"""deepi2p.loggers: the W&B API key from the environment or ~/.netrc; an offline run written locally."""

from pathlib import Path

import pytest

from deepi2p.loggers import WandbLogger, wandb_api_key_configured


def test_api_key_is_found_in_the_environment_or_netrc(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert not wandb_api_key_configured()
    (tmp_path / ".netrc").write_text("machine example.org login a password b\n")
    assert not wandb_api_key_configured()
    (tmp_path / ".netrc").write_text("machine api.wandb.ai login user password 0123456789\n")
    assert wandb_api_key_configured()
    (tmp_path / ".netrc").unlink()
    monkeypatch.setenv("WANDB_API_KEY", "0123456789")
    assert wandb_api_key_configured()


@pytest.fixture
def clean_wandb():
    """Other tests of this process leave a disabled run open (Lightning's logger
    adopts an open run) and wandb's settings singleton: start from a clean wandb
    and leave one."""
    import wandb

    wandb.finish()
    wandb.teardown()
    yield
    wandb.finish()
    wandb.teardown()


def test_offline_run_is_written_locally_with_its_dashboard_fields(tmp_path, monkeypatch, capfd, clean_wandb):
    # WANDB_MODE from the environment wins; offline writes a run to sync later
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.chdir(tmp_path)
    logger = WandbLogger(save_dir="runs", group="kitti-attention", tags=["kitti"], job_type="eval")
    logger.log_metrics({"val/success": 0.5}, step=1)
    run = logger.experiment
    assert (run.group, list(run.tags), run.job_type, run.project) == ("kitti-attention", ["kitti"], "eval", "deepi2p")
    run.finish()
    runs = list(Path("runs/wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("run-*.wandb"))
    # no deprecation noise from a setting the project never uses
    assert "anonymous" not in capfd.readouterr().err
