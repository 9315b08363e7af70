"""The front door: ``cortex_sdk`` exports the public API lazily, and the README's script runs through it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import cortex_sdk

README = Path(__file__).resolve().parents[1] / "README.md"


def test_every_name_in_all_resolves():
    missing = [name for name in cortex_sdk.__all__ if getattr(cortex_sdk, name, None) is None]
    assert not missing
    assert set(cortex_sdk.__all__) <= set(dir(cortex_sdk))
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        cortex_sdk.nothing_here  # noqa: B018


def test_importing_the_package_loads_neither_torch_nor_mujoco():
    """``cortex --version`` imports the package: it must stay a fraction of a second."""
    code = ("import sys, cortex_sdk; from cortex_sdk import registry, errors, ConfigError; "
            "print(sorted(m for m in ('torch', 'mujoco', 'pinocchio', 'mink') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_sim_package_exports_lazily():
    import cortex_sdk.sim as sim
    from cortex_sdk.sim.trial import run_trial

    assert sim.run_trial is run_trial and sim.Simulation is cortex_sdk.Simulation
    assert all(getattr(sim, name, None) is not None for name in sim.__all__)


def _readme_script() -> str:
    section = README.read_text().split("## Scripting", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_script_runs(tmp_path, monkeypatch, capsys):
    """The README's block verbatim, with the recipe and the deployment shrunk to test sizes."""
    recipe, deploy_config = cortex_sdk.RecipeConfig, cortex_sdk.DeployConfig

    def tiny_recipe(**kw):
        kw.update(preset="tiny", episodes=2, workers=1, time_limit_s=3.0, encoder_steps=4, pro_steps=4,
                  finetune_steps=4, batch_size=8, finetune_batch_size=8, reactive=False, estimator_steps=20,
                  rollout_episodes=1, model=(), progress=False)
        return recipe(**kw)

    monkeypatch.setattr(cortex_sdk, "RecipeConfig", tiny_recipe)
    monkeypatch.setattr(cortex_sdk, "DeployConfig", lambda **kw: deploy_config(**{**kw, "seconds": 1.0}))
    monkeypatch.chdir(tmp_path)
    exec(compile(_readme_script(), str(README), "exec"), {"__name__": "readme"})
    out = capsys.readouterr().out
    assert "expert: True" in out, out
    assert re.search(r"cortex: (True|False) \d+ decisions", out), out
    assert (tmp_path / "runs" / "pp" / "cortex" / "record.json").is_file()
