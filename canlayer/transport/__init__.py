"""Choosing and opening the CAN transport between the ECU and plant emulators.

The bench always talks python-can; this module only maps a user-facing transport name to a
python-can ``(interface, channel)`` pair and turns the many ways a bus can fail to open into one
:class:`TransportError` with a one-line message suitable for a CLI.
"""

from __future__ import annotations

import os
import socket

import can

TRANSPORTS = ("auto", "virtual", "unix", "socketcan")

_DEFAULT_CHANNELS = {"unixcan": "hil0", "virtual": "hil0", "socketcan": "vcan0"}


class TransportError(ValueError):
    """A transport cannot be used here; the message is one line meant for the user."""


def socketcan_available() -> bool:
    """True if this kernel supports AF_CAN raw sockets (many containers and CI kernels don't)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    sock.close()
    return True


def netdev_exists(name: str) -> bool:
    """True if a network interface (e.g. ``vcan0``) exists."""
    return bool(name) and "/" not in name and os.path.exists(f"/sys/class/net/{name}")


def _check_socketcan(channel: str) -> None:
    if not socketcan_available():
        raise TransportError(
            "socketcan: this kernel has no AF_CAN support; use --transport unix instead"
        )
    if not netdev_exists(channel):
        raise TransportError(
            f"socketcan: interface {channel!r} does not exist (sudo modprobe vcan && "
            f"sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}), "
            "or use --transport unix"
        )


def configured_interface() -> tuple[str, str | None] | None:
    """The interface named by python-can's own configuration (``CAN_INTERFACE``/``CAN_CHANNEL``,
    ``CAN_CONFIG``, ``~/.canrc``, ``/etc/can.conf``, ``can.rc``), or None if nothing is set.

    ``can.util.load_config()`` raises CanInterfaceNotImplementedError('Unknown interface type
    "None"') when nothing is configured, and the same for a misspelt name; both mean "not usable"
    here, so auto-selection falls through to the built-in choices."""
    try:
        config = can.util.load_config()
    except (can.CanInterfaceNotImplementedError, ValueError, TypeError):
        return None
    interface = config.get("interface")
    if not interface:
        return None
    channel = config.get("channel")
    return str(interface), None if channel is None else str(channel)


def resolve_transport(transport: str, channel: str | None) -> tuple[str, str]:
    """Map a transport name from :data:`TRANSPORTS` to a python-can ``(interface, channel)``.

    ``auto`` prefers an explicit python-can configuration, then a real ``vcan0``, and falls back
    to ``unixcan`` which works on any POSIX kernel.
    """
    if transport == "unix":
        return "unixcan", channel or _DEFAULT_CHANNELS["unixcan"]
    if transport == "virtual":
        return "virtual", channel or _DEFAULT_CHANNELS["virtual"]
    if transport == "socketcan":
        chan = channel or _DEFAULT_CHANNELS["socketcan"]
        _check_socketcan(chan)
        return "socketcan", chan
    if transport == "auto":
        return _resolve_auto(channel)
    raise TransportError(
        f"unknown transport {transport!r}; valid transports: {', '.join(TRANSPORTS)}"
    )


def _resolve_auto(channel: str | None) -> tuple[str, str]:
    configured = configured_interface()
    if configured is not None:
        interface, conf_channel = configured
        chan = channel or conf_channel or _DEFAULT_CHANNELS.get(interface)
        if chan is None:
            raise TransportError(
                f"python-can configuration names interface {interface!r} but no channel; "
                "set CAN_CHANNEL or pass a channel"
            )
        return interface, chan
    if socketcan_available() and netdev_exists(channel or "vcan0"):
        return "socketcan", channel or "vcan0"
    return "unixcan", channel or _DEFAULT_CHANNELS["unixcan"]


def open_bus(interface: str, channel: str, receive_own_messages: bool = False) -> can.BusABC:
    """Open a python-can bus; any failure becomes a one-line :class:`TransportError`."""
    try:
        return can.Bus(
            interface=interface, channel=channel, receive_own_messages=receive_own_messages
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise TransportError(f"cannot open {interface} bus {channel!r}: {text}") from exc


__all__ = [
    "TRANSPORTS",
    "TransportError",
    "configured_interface",
    "open_bus",
    "resolve_transport",
    "socketcan_available",
]
