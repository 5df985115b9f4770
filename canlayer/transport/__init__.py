"""Choosing and opening the CAN transport between the ECU and plant emulators.

The bench always talks python-can; this module maps a user-facing transport name to a
python-can ``(interface, channel)`` and turns the many ways a bus can fail to open into one
:class:`TransportError` line.

Safe by default: ``auto`` only ever picks a bus that cannot reach hardware (python-can's
``virtual``, our ``unixcan``, or a SocketCAN ``vcan*``). A physical interface, from the command
line or from python-can's own configuration (``CAN_INTERFACE``, ``~/.canrc``), is used only when
named explicitly (``--transport pcan --channel PCAN_USBBUS1``, ``--transport socketcan --channel
can0``), and the choice then carries a note saying that it transmits on a physical bus.
Interfaces that send over an IP network are refused: this bench never leaves the machine.
"""

from __future__ import annotations

import os
import re
import socket
from pathlib import Path
from typing import NamedTuple

import can

TRANSPORTS = ("auto", "virtual", "unix", "socketcan")
LOCAL_INTERFACES = ("virtual", "unixcan")
DEFAULT_VCAN = "vcan0"
_CHANNEL_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_NETDEV_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,14}")


class TransportError(ValueError):
    """A transport cannot be used here; the message is one line meant for the user."""


class BusChoice(NamedTuple):
    """The resolved bus. ``channel`` None: the caller picks one (a unique name per run);
    ``physical``: it may reach hardware; ``note``: one line to show the user, or None."""

    interface: str
    channel: str | None
    physical: bool = False
    note: str | None = None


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


def is_local_bus(interface: str, channel: str | None) -> bool:
    """A bus that cannot reach hardware: virtual, unixcan, or a SocketCAN vcan interface."""
    if interface in LOCAL_INTERFACES:
        return True
    return interface == "socketcan" and bool(channel) and str(channel).startswith("vcan")


def known_interfaces() -> frozenset[str]:
    """python-can's interface names (its own and the ``can.interface`` entry points)."""
    return frozenset(can.interfaces.VALID_INTERFACES)


def _refuse_network(interface: str) -> None:
    if interface.startswith("udp") or interface == "socketcand":
        raise TransportError(f"interface {interface!r} sends over the network; this bench stays "
                             "on the machine: use --transport unix (or socketcan on vcan)")


def check_channel(interface: str, channel: str) -> None:
    """Refuse a channel name the bus or the candump log cannot carry (spaces, slashes...)."""
    pattern = _NETDEV_NAME if interface == "socketcan" else _CHANNEL_NAME
    if not pattern.fullmatch(channel):
        raise TransportError(
            f"bad channel {channel!r} for {interface}: use letters, digits, '_', '.' or '-' "
            f"(at most {15 if interface == 'socketcan' else 64} characters)")


ARPHRD_CAN = 280  # /sys/class/net/NAME/type of a CAN interface (linux/if_arp.h)


def is_can_netdev(name: str) -> bool:
    try:
        return int(Path(f"/sys/class/net/{name}/type").read_text()) == ARPHRD_CAN
    except (OSError, ValueError):
        return False


def _check_socketcan(channel: str) -> None:
    if netdev_exists(channel) and not is_can_netdev(channel):
        raise TransportError(f"socketcan: {channel!r} is a network interface but not a CAN "
                             "one; name a CAN interface (vcan0, can0)")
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

    ``can.util.load_config()`` raises for an unknown name; that is re-read here so that a typo
    in the configuration is reported instead of silently ignored."""
    try:
        config = can.util.load_config()
    except (can.CanInterfaceNotImplementedError, ValueError, TypeError) as exc:
        text = str(exc)
        match = re.search(r'"([^"]+)"', text)
        name = match.group(1) if match else ""
        if name and name != "None":
            raise TransportError(
                f"python-can's configuration (CAN_INTERFACE, ~/.canrc) names unknown interface "
                f"{name!r}") from None
        return None
    interface = config.get("interface")
    if not interface:
        return None
    channel = config.get("channel")
    return str(interface), None if channel is None else str(channel)


def _explicit(interface: str, channel: str | None) -> BusChoice:
    """``--transport NAME`` for a python-can interface other than the built-in choices."""
    _refuse_network(interface)
    if interface not in known_interfaces():
        raise TransportError(
            f"unknown transport {interface!r}; valid transports: {', '.join(TRANSPORTS)}, or a "
            "python-can interface name (pcan, kvaser, ...) for a physical bus")
    if not channel:
        raise TransportError(f"--transport {interface} needs --channel (the adapter's channel)")
    return BusChoice(interface, channel, not is_local_bus(interface, channel),
                     None if is_local_bus(interface, channel)
                     else f"transmitting on the physical bus {interface} {channel}")


def resolve_transport(transport: str, channel: str | None) -> BusChoice:
    """Map a transport name to the bus to open (see the module docstring).

    ``unix``/``virtual`` without a channel leave it None: the runner gives each run its own.
    """
    if channel is not None and channel == "":
        raise TransportError("--channel is empty")
    if transport == "unix":
        if channel:
            check_channel("unixcan", channel)
        return BusChoice("unixcan", channel)
    if transport == "virtual":
        if channel:
            check_channel("virtual", channel)
        return BusChoice("virtual", channel)
    if transport == "socketcan":
        chan = channel or DEFAULT_VCAN
        check_channel("socketcan", chan)
        _check_socketcan(chan)
        physical = not is_local_bus("socketcan", chan)
        return BusChoice("socketcan", chan, physical,
                         f"transmitting on the physical bus socketcan {chan}" if physical else None)
    if transport == "auto":
        return _resolve_auto(channel)
    return _explicit(transport, channel)


def _resolve_auto(channel: str | None) -> BusChoice:
    note = None
    configured = configured_interface()
    if configured is not None:
        interface, conf_channel = configured
        chan = channel or conf_channel
        if is_local_bus(interface, chan or (DEFAULT_VCAN if interface == "socketcan" else None)):
            if interface == "socketcan":
                chan = chan or DEFAULT_VCAN
                _check_socketcan(chan)
            if chan:
                check_channel(interface, chan)
            return BusChoice(interface, chan)
        note = (f"python-can's configuration names {interface} {chan or ''}".rstrip()
                + ": a physical bus, which --transport auto never uses (pass --transport "
                f"{interface} --channel ... to transmit on it)")
    if socketcan_available() and netdev_exists(channel or DEFAULT_VCAN) \
            and (channel or DEFAULT_VCAN).startswith("vcan"):
        return BusChoice("socketcan", channel or DEFAULT_VCAN, False, note)
    if channel:
        check_channel("unixcan", channel)
    return BusChoice("unixcan", channel, False, note)


def open_bus(interface: str, channel: str, receive_own_messages: bool = False,
             fd: bool = False, can_filters: can.typechecking.CanFilters | None = None
             ) -> can.BusABC:
    """Open a python-can bus; any failure becomes a one-line :class:`TransportError`.
    ``fd``: the bus carries CAN FD frames (SocketCAN: the socket's ``CAN_RAW_FD_FRAMES``, the
    interface needs the FD MTU 72; unixcan and virtual carry them always). ``can_filters``:
    python-can's acceptance filters (SocketCAN applies them in the kernel): a tester that
    listens to one id does not wake for every frame of a 1 kHz run."""
    _refuse_network(interface)
    extra: dict = {"fd": True} if fd and interface == "socketcan" else {}
    if can_filters is not None:
        extra["can_filters"] = can_filters
    try:
        return can.Bus(
            interface=interface, channel=channel, receive_own_messages=receive_own_messages,
            **extra,
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise TransportError(f"cannot open {interface} bus {channel!r}: {text}") from exc


__all__ = [
    "TRANSPORTS",
    "BusChoice",
    "TransportError",
    "check_channel",
    "configured_interface",
    "is_local_bus",
    "open_bus",
    "resolve_transport",
    "socketcan_available",
]
