"""``actnet ubii``: serve a bundle through a Ubi Interact master node (docs/UBII.md)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..signals import StopFlag
from .common import USER_ERRORS, console, error, fail


def ubii_command(
    bundle: Annotated[Optional[Path], typer.Argument(help="Model bundle folder: a free-body bundle or a jointed policy bundle (answers \\[time step, action] to \\[time step, observation]); default: the pretrained free-body bundle (pretrained-jointed: the jointed one).", show_default=False)] = None,
    master: Annotated[str, typer.Option(help="The master's service endpoint, HOST[:PORT] (ZeroMQ; port 8101 unless given).")] = "127.0.0.1:8101",
    input_topic: Annotated[str, typer.Option(help="Topic of \\[time step, features] float lists; '*' matches one path segment (one avatar each).")] = "/actnet/state",
    output_topic: Annotated[str, typer.Option(help="Topic the \\[time step, velocities] answers go to ('*' as in --input-topic).")] = "/actnet/action",
    frame: Annotated[Optional[str], typer.Option(help="'unity' (the thesis's client: Unity axes; the bundle's features, Euler degrees for a thesis bundle, rotation vectors for a rotvec one) or 'world' (actnet's frame). Default: unity for a free-body bundle, world for a jointed policy bundle (served in actnet's frame only).", show_default=False)] = None,
    name: Annotated[str, typer.Option(help="Client name shown by the master.")] = "actnet",
    threads: Annotated[int, typer.Option(min=0, help="ONNX Runtime intra-op threads.")] = 1,
    timeout: Annotated[float, typer.Option(min=0.01, help="Seconds to wait for each of the master's service replies.")] = 3.0,
    liveness: Annotated[float, typer.Option(min=0.1, help="Seconds of silence after which the master is asked whether it still knows this client (it re-registers after a restart).")] = 2.0,
    forget_after: Annotated[float, typer.Option(min=0.01, help="Forget an avatar (its window and last step) after its topic was silent this many seconds.")] = 5.0,
    verbose: Annotated[bool, typer.Option("--verbose", help="Log every new avatar and reconnect.")] = False,
) -> None:
    """Register with a Ubi master, subscribe to the input topic and answer every record
    \\[time step, features] newer than the last answered on its topic with \\[time step,
    velocities] on the output topic. Re-registers when the master restarts; deregisters on
    Ctrl-C or SIGTERM and prints its counts."""
    from ..nn.bundle import resolve_bundle
    from ..ubii.bridge import TopicRoute, UbiiBridge
    from ..ubii.client import UbiiClient, UbiiError

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="actnet ubii: %(message)s")
    try:
        bridge = UbiiBridge(resolve_bundle(bundle), TopicRoute(input_topic, output_topic), frame=frame, threads=threads, forget_after=forget_after)
        client = UbiiClient(master, name=name, timeout=timeout, liveness=liveness)
        client.register()
    except UbiiError as exc:
        fail(exc, code=1)
    except USER_ERRORS as exc:
        fail(exc)
    try:
        bridge.subscribe(client)
    except UbiiError as exc:
        client.close()  # registered: deregister before giving up
        fail(exc, code=1)
    except USER_ERRORS as exc:
        fail(exc)
    stop = StopFlag().install()
    print(f"actnet ubii: {bridge.bundle.path} as client {client.id} of {client.host}:{client.service_port}: {input_topic} -> {output_topic}", flush=True)
    try:
        bridge.serve(client, should_stop=stop.is_set)
    except UbiiError as exc:  # not a master restart (that is survived): report it, still deregister
        error(exc)
    finally:
        client.close(deregister=True)
    summary = bridge.summary() | {"reconnects": client.reconnects}
    console.print(f"actnet ubii: stopped {json.dumps(summary)}", highlight=False)
