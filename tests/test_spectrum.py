"""Kernel spectra of a trained model (umeda_flwr/spectrum.py, `umeda spectrum`)."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import umeda_flwr.nn.attention as attention
from umeda_flwr.cli import app
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_global, num_actions
from umeda_flwr.nn.model import build_model
from umeda_flwr.spectrum import kernel_spectra, recorded_kernels, summarize
from umeda_flwr.training import predict, to_tensors

TINY = {
    "data.global-test-samples": 12,
    "model.d-model": 16,
    "model.heads": 2,
    "model.layers": 2,
    "model.features": 8,
}


def _setup(gate="soft"):
    cfg = UmedaConfig.from_run_config({**TINY, "model.gate": gate})
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=0)
    data = [to_tensors(d) for _, d in load_global(cfg)]
    return cfg, model, data


def test_spectra_are_the_singular_values_of_every_recorded_kernel():
    # Prepare
    _, model, data = _setup()
    with torch.no_grad(), recorded_kernels() as kernels:
        for group in data:
            predict(model, group)
    # Execute
    ratios = kernel_spectra(model, data)
    # Assert: one row per (sample, layer, head), numpy's SVD of the same kernels, normalized.
    samples = sum(len(g) for g in data)
    assert ratios.shape == (samples * 2 * 2, 16 // 2)
    stacked = torch.cat(kernels).double().numpy()
    s = np.linalg.svd(stacked, compute_uv=False)
    np.testing.assert_allclose(ratios.numpy(), s / s[:, :1], rtol=1e-9, atol=1e-12)
    assert torch.all(ratios[:, 0] == 1) and torch.all(ratios[:, :-1] >= ratios[:, 1:])


def test_the_gate_is_restored_also_when_the_block_fails():
    gate = attention.spectral_gate
    with pytest.raises(RuntimeError), recorded_kernels():
        assert attention.spectral_gate is not gate
        raise RuntimeError("boom")
    assert attention.spectral_gate is gate


def test_summary_counts_what_a_hard_gate_keeps():
    ratios = torch.tensor([[1.0, 0.3, 0.1], [1.0, 0.6, 0.25], [1.0, 0.1, 0.0]], dtype=torch.float64)
    out = summarize(ratios, taus=(0.2, 0.5))
    # s_i / s_1 > 0.2: 2, 3, 1 values; > 0.5: 1, 2, 1.
    assert out["hard_gate_kept_mean"] == {"0.2": 2.0, "0.5": pytest.approx(4 / 3)}
    # s_2 / s_1 <= 0.2: only the last; <= 0.5: the first and the last.
    assert out["rank_one_share"] == {"0.2": pytest.approx(1 / 3), "0.5": pytest.approx(2 / 3)}
    assert out["quantiles"]["p50"] == [1.0, 0.3, 0.1]


def test_cli_reports_a_run_folder_and_refuses_other_folders(tmp_path):
    # Prepare: a run folder as the ServerApp leaves it.
    cfg, model, data = _setup(gate="none")
    (tmp_path / "results.json").write_text(json.dumps({"config": cfg.to_run_config()}))
    torch.save(model.state_dict(), tmp_path / "model.pt")
    runner = CliRunner()
    # Execute
    ok = runner.invoke(app, ["spectrum", str(tmp_path), "--json"])
    text = runner.invoke(app, ["spectrum", str(tmp_path)])
    bad = runner.invoke(app, ["spectrum", str(tmp_path / "nope")])
    # Assert
    assert ok.exit_code == 0, ok.output
    report = json.loads(ok.output)
    assert report["gate"] == "none" and report["kernels"] == sum(len(g) for g in data) * 4
    assert "hard gate at tau keeps" in text.output
    assert bad.exit_code == 1 and "not a finished UMEDA run folder" in bad.output
