"""Opening the CAN bus, with python-can's own layered configuration.

Order (python-can's ``can.util.load_config``): explicit arguments, then ``can.rc``, then the
environment (``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` as JSON), then
the config files (``~/.can``, ``~/.canrc``, ``/etc/can.conf``, or ``--can-config PATH``) with an
optional ``context`` section. Where nothing names an interface: socketcan on vcan0 with CAN FD.
An interface the user names is used as given, never silently replaced.
"""

from __future__ import annotations

import errno
import logging
import os

import can

from bus_tools.errors import BusConfigError, BusUnavailableError

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNELS = {"socketcan": "vcan0", "virtual": "moose-hil"}
ALLOW_HOST_MULTICAST_ENV = "MOOSE_HIL_ALLOW_HOST_MULTICAST"


def resolve_bus_config(interface: str | None = None, channel: str | None = None, *,
                       config_file: str | None = None, context: str | None = None) -> dict:
    """The bus configuration after python-can's layering, with this project's defaults."""
    given = {key: value for key, value in (("interface", interface), ("channel", channel))
             if value}
    try:
        config = dict(can.util.load_config(path=config_file, config=given, context=context))
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        if '"None"' not in str(exc):
            named = interface or os.environ.get("CAN_INTERFACE") or str(exc)
            raise BusConfigError(f"unknown CAN interface {named!r}: expected one of "
                                 f"{', '.join(sorted(can.VALID_INTERFACES))}") from exc
        # nothing anywhere names an interface: the project's default, lowest priority
        config = dict(can.util.load_config(path=config_file, context=context, config={
            **given, "interface": DEFAULT_INTERFACE}))
    if not config.get("interface"):
        config["interface"] = DEFAULT_INTERFACE
    if config["interface"] not in can.VALID_INTERFACES:
        raise BusConfigError(f"unknown CAN interface {config['interface']!r}: expected one of "
                             f"{', '.join(sorted(can.VALID_INTERFACES))}")
    if not config.get("channel"):
        if config["interface"] == "udp_multicast":
            from bus_tools.host.netns import udp_multicast_bus_kwargs
            config.update({k: v for k, v in udp_multicast_bus_kwargs().items()
                           if config.get(k) is None})
        elif config["interface"] in DEFAULT_CHANNELS:
            config["channel"] = DEFAULT_CHANNELS[config["interface"]]
        else:
            raise BusConfigError(f"no CAN channel given for interface {config['interface']!r}: "
                                 "expected --channel, CAN_CHANNEL or a config file entry")
    config.setdefault("fd", True)
    if config["interface"] == "udp_multicast":
        config.setdefault("hop_limit", 1)
    return config


def describe(config: dict) -> str:
    return f"{config.get('interface')}:{config.get('channel')}"


def open_bus(config: dict) -> can.BusABC:
    """Open the configured bus; failures become errors that name the interface and channel."""
    interface, channel = config.get("interface"), config.get("channel")
    if interface == "udp_multicast" and os.environ.get(ALLOW_HOST_MULTICAST_ENV) != "1":
        from bus_tools.host.netns import in_private_netns, non_private_interfaces
        if not in_private_netns():
            others = ", ".join(non_private_interfaces()) or "none, not even lo"
            raise BusUnavailableError(
                f"udp_multicast with network interfaces other than lo here ({others}) would "
                "send multicast on this machine's network: expected a private network "
                "namespace whose only interface is lo (as root: `unshare -n`, then `ip link set "
                "lo up` and `ip route add 224.0.0.0/4 dev lo`; `moose-hil run` makes one "
                f"itself), or set {ALLOW_HOST_MULTICAST_ENV}=1 if that network is yours to use")
    try:
        bus = can.Bus(**config)
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        raise BusConfigError(f"CAN interface {interface!r} cannot be used here: {exc}") from exc
    except (OSError, can.exceptions.CanError, ValueError) as exc:
        code = getattr(exc, "errno", None)
        if code is None and isinstance(exc.__cause__, OSError):
            code = exc.__cause__.errno
        if interface == "socketcan" and code == errno.EAFNOSUPPORT:
            raise BusUnavailableError(
                f"SocketCAN is not available on this kernel (opening {channel!r}: {exc}); "
                "expected a Linux kernel with CONFIG_CAN, or another interface "
                "(--interface virtual / udp_multicast)") from exc
        if interface == "socketcan" and code in (errno.ENODEV, errno.ENXIO):
            raise BusUnavailableError(
                f"CAN channel {channel!r} does not exist: expected an existing SocketCAN "
                f"interface that is up (`moose-hil vcan up` creates vcan0)") from exc
        hint = ""
        if interface == "udp_multicast":
            hint = ("; expected lo up with the multicast range routed to it (`ip link set lo up "
                    "&& ip route add 224.0.0.0/4 dev lo`)")
        raise BusUnavailableError(f"cannot open CAN interface {interface!r} channel "
                                  f"{channel!r}: {exc}{hint}") from exc
    if interface == "socketcan":
        from bus_tools.host.vcan import vcan_status
        status = vcan_status(str(channel))
        if " down" in status or "missing" in status:
            bus.shutdown()
            raise BusUnavailableError(f"CAN channel {channel!r} is not usable ({status}): "
                                      "expected an interface that is up with CAN FD (mtu 72)")
    log.info("opened CAN bus %s", describe(config))
    return bus
