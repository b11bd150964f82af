"""Whether work on a tensor may leave torch (NumPy, a numba kernel) for a faster form.

The STN's no-grad path (``stn.numpy_path``) and the compiled sampling mask
(``visibility.sampling_mask``) read and write tensors' memory directly. That is only right in
plain eager torch: a trace, script or compile records torch ops, and a torch.func transform or
a forward-mode AD tangent carries values that NumPy does not see.
"""
from __future__ import annotations

import torch
import torch.autograd.forward_ad as _forward_ad

__all__ = ["plain_eager"]


def plain_eager(tensor: torch.Tensor) -> bool:
    """True outside a trace, script, compile and torch.func transform, for a ``tensor`` without
    a forward-mode AD tangent. (``torch._C._are_functorch_transforms_active`` is private; torch
    has no public test for an active transform.)"""
    if torch._C._are_functorch_transforms_active() or _forward_ad.unpack_dual(tensor).tangent is not None:
        return False
    return not (torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling())
