"""Which torch device to run on: one policy for the encoder, the scorer and the VLM.

``auto`` takes the GPU when there is one and the CPU otherwise; an explicit ``cuda`` or
``cuda:N`` that this machine cannot give is refused (never silently moved to the CPU, which
would run the robot's monitor several times slower than asked); anything else is refused.
"""

from __future__ import annotations

import re

from fidel_ros.errors import CoreError

DEFAULT_DEVICE = 'auto'
DEVICE_HELP = 'cpu, cuda, cuda:N or auto (auto: CUDA when present, else the CPU)'
_DEVICE = re.compile(r'cpu|auto|cuda(:\d+)?')


class DeviceError(CoreError, ValueError):
    """A device this machine cannot give, or not a device at all; the message says the fix."""


def check_device_name(device: str, setting: str = 'device') -> str:
    """``device`` if it names a device (cpu, cuda, cuda:N, auto), else DeviceError."""
    if not isinstance(device, str) or not _DEVICE.fullmatch(device):
        raise DeviceError(f'unknown {setting} {device!r}: use cpu, cuda, cuda:N or auto')
    return device


def resolve_device(device: str, setting: str = 'device') -> str:
    """The torch device to use for ``device`` (see the module docstring), or DeviceError.

    ``setting`` names the option in the message (``device``, ``vlm.device``, ...).
    """
    check_device_name(device, setting)
    # heavy: torch is imported here, not at the top, because the CLI's parser imports
    # modules that use this one and `fidel --help` must not load torch
    import torch

    available = torch.cuda.is_available()
    if device == 'auto':
        return 'cuda' if available else 'cpu'
    if device.startswith('cuda'):
        if not available:
            raise DeviceError(
                f'{setting} {device!r} asks for a GPU but CUDA is not available on this '
                f'machine: set {setting} to cpu, or to auto (CUDA when present, else the CPU)')
        index = int(device.partition(':')[2] or 0)
        count = torch.cuda.device_count()
        if index >= count:
            raise DeviceError(f'{setting} {device!r}: this machine has {count} CUDA '
                              f'device(s), cuda:0 to cuda:{count - 1}; pick one of them')
    return device
