"""torch's own jit-script deprecation notices are silenced where torchhand loads the code raising them."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CODE = """
import torch
try:
    torch.func.jvp(torch.sin, (torch.ones(2),), (torch.ones(2),))
    print("plain jvp ran")
except DeprecationWarning:
    print("plain jvp raised")
import torchhand as th
from torchhand.optim.icp_pso import _compile
th.Optimizer(th.HandModel())
r, j = torch.func.jvp(torch.sin, (torch.zeros(2),), (torch.ones(2),))
_compile(torch.sin)
import torch._inductor.fx_passes.pre_grad
print("after the optimizer", j.tolist())
"""


def test_optimizer_makes_jvp_and_inductor_load_under_W_error():
    """A fresh process under ``-W error`` (the modules load once per process): a plain first jvp raises
    torch's DeprecationWarning; after building an Optimizer and a compiled function, jvp runs and
    inductor's passes import."""
    done = subprocess.run([sys.executable, "-W", "error", "-c", _CODE], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    # torch raising the notice is why the guard exists: if a torch release stops, this says so
    assert "plain jvp raised" in done.stdout, done.stdout + done.stderr
    assert done.returncode == 0 and "after the optimizer [1.0, 1.0]" in done.stdout, done.stdout + done.stderr
