"""Device errors. Each is an :class:`~nlospipe.errors.NlosError`, so the CLI prints its message."""

from __future__ import annotations

from nlospipe.errors import NlosError, SettingsError


class DeviceError(NlosError):
    """A device is absent, refused a request, or kept failing after the bounded retries."""


class DeviceAbsentError(DeviceError):
    """The device cannot be found or opened."""


class DeviceLimitError(DeviceError, SettingsError):
    """A requested setting lies outside the device's limits; raised before anything is sent."""


class TransientDeviceError(DeviceError):
    """A fault that a retry may clear: a timeout, a disconnect, a short or corrupt frame."""


class DeviceTimeoutError(TransientDeviceError):
    """The device did not accept or deliver data in time."""


class DeviceDisconnectedError(TransientDeviceError):
    """The device went away (unplugged, reset, powered off)."""


class FrameError(TransientDeviceError):
    """A frame failed validation: short, bad header, bad checksum, out of sequence."""
