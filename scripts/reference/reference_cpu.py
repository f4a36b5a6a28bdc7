"""The OC-STORM reference on a CPU, from outside, for the scripts beside this one.

The reference is written for bf16 autocast on CUDA and hard-codes CUDA for some buffers; these
change that in the calling process only (nothing of the reference is edited or copied):

- `run_on_cpu`: `torch.zeros` and `torch.empty` put a "cuda" device on the CPU, and
  `Tensor.cuda` returns the tensor itself;
- `fp32`: a module's mixed precision off (`use_amp`, `amp_tensor_dtype`) and its GradScaler
  replaced by a disabled one;
- `stub_tqdm`: a stand-in for `tqdm` (imported by the reference's `agent.py`) where it is not
  installed.
"""

import functools
import importlib.machinery
import sys
import types


def run_on_cpu(torch):
    """Puts the reference's hard-coded CUDA tensors on the CPU."""

    def cpu_device(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            device = kwargs.get("device")
            if device is not None and torch.device(device).type == "cuda":
                kwargs["device"] = "cpu"
            return fn(*args, **kwargs)

        return wrapper

    torch.zeros = cpu_device(torch.zeros)
    torch.empty = cpu_device(torch.empty)
    torch.Tensor.cuda = lambda self, *args, **kwargs: self


def fp32(torch, module):
    """Mixed precision off: the reference checks these attributes at every call."""
    module.use_amp = False
    module.amp_tensor_dtype = torch.float32
    module.scaler = torch.amp.GradScaler("cpu", enabled=False)


def stub_tqdm():
    """A `tqdm` module where none is installed."""
    try:
        import tqdm  # noqa: F401  (the reference's agent.py imports it)
    except ImportError:
        stub = types.ModuleType("tqdm")
        stub.tqdm = lambda it=None, *a, **k: it
        # torch 2.16 probes optional modules with importlib.util.find_spec, which raises on a
        # module in sys.modules whose __spec__ is None ("tqdm.__spec__ is None").
        stub.__spec__ = importlib.machinery.ModuleSpec("tqdm", None)
        sys.modules["tqdm"] = stub
