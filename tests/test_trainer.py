"""DeepI2PTrainer: bf16 on a CPU without native bf16 trains in float32."""


def test_bf16_on_a_cpu_without_native_bf16_trains_in_float32(monkeypatch, caplog):
    # configs/synthetic.yaml trains in bf16-mixed; where the CPU lacks AVX512-BF16 / AMX, oneDNN
    # emulates it (the config's steps 10x slower), so the trainer falls back to 32-true and says so
    from deepi2p import trainer as lightning_cli

    quiet = dict(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    monkeypatch.setattr(lightning_cli, "cpu_has_bf16", lambda: False)
    with caplog.at_level("WARNING", logger="deepi2p.trainer"):
        trainer = lightning_cli.DeepI2PTrainer(precision="bf16-mixed", **quiet)
    assert trainer.precision == "32-true"
    assert "no native bf16" in caplog.text and "--trainer.bf16_fallback false" in caplog.text
    assert lightning_cli.DeepI2PTrainer(precision="bf16-mixed", bf16_fallback=False, **quiet).precision == "bf16-mixed"
    assert lightning_cli.DeepI2PTrainer(precision="64-true", **quiet).precision == "64-true"
    monkeypatch.setattr(lightning_cli, "cpu_has_bf16", lambda: True)
    assert lightning_cli.DeepI2PTrainer(precision="bf16-mixed", **quiet).precision == "bf16-mixed"
