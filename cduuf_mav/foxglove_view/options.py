"""The ``--foxglove`` options of ``cduuf gcs`` and ``cduuf up``, and starting the live view from them."""

from __future__ import annotations

import argparse
import socket
from typing import Any

from cduuf_mav.foxglove_view import DEFAULT_PORT, DEFAULT_SCENE_HZ


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {p}")
    return p


def add_foxglove_arguments(ap: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT]`` and ``--foxglove-host HOST``."""
    g = ap.add_argument_group("live view in Foxglove (docs/recording.md, Foxglove channels)")
    g.add_argument("--foxglove", type=_port, nargs="?", const=DEFAULT_PORT, default=None, metavar="PORT",
                   help=f"serve the run over the Foxglove WebSocket protocol on PORT (default {DEFAULT_PORT}, the "
                        "Foxglove app's): the 3D scene, transforms, vehicle fixes and the per-tick numbers; open "
                        "ws://HOST:PORT in Foxglove with the layout cduuf_mav/foxglove_view/layout.json (default: off)")
    g.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address the Foxglove server listens on (default 127.0.0.1; 0.0.0.0 for other machines)")


def check_port_free(host: str, port: int) -> None:
    """Raise ValueError (the message names ``--foxglove``) when ``host:port`` is taken over TCP."""
    from cduuf_mav.foxglove_view.live import port_taken_message

    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT leftovers are not a clash
    try:
        s.bind((host, port))
    except OSError:
        raise ValueError(port_taken_message(host, port)) from None
    finally:
        s.close()


def live_view_from_args(args: argparse.Namespace, scenario: Any, config: Any, avoid_cpu: int | None = None) -> Any:
    """The :class:`~cduuf_mav.foxglove_view.live.LiveView` asked for by ``--foxglove``, or None.
    Raises ``LiveViewError`` (port taken)."""
    if getattr(args, "foxglove", None) is None:
        return None
    from cduuf_mav.foxglove_view.live import LiveView
    from cduuf_mav.foxglove_view.scene import SceneBuilder

    builder = SceneBuilder(scenario.feature_names, float(config.d_min_m), scenario.datum)
    return LiveView(builder, port=int(args.foxglove), host=str(args.foxglove_host), scene_hz=DEFAULT_SCENE_HZ,
                    avoid_cpu=avoid_cpu, name=f"cduuf-mav {scenario.name}")
