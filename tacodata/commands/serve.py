"""``tacodata serve``: host a generator over HTTP for ``--generator remote:URL``."""

from __future__ import annotations

from typing import Annotated

import typer


def serve(
    spec: Annotated[str, typer.Argument(help="The generator to serve, e.g. 'vtdit:CKPT' or 'sim'.",
                                        show_default=False)],
    port: Annotated[int, typer.Option(help="TCP port.")] = 8765,
    host: Annotated[str, typer.Option(help="Address to bind; any but 127.0.0.1 needs a token.")] = "127.0.0.1",
    token: Annotated[str | None, typer.Option(help="Required bearer token (or TACODATA_TOKEN).",
                                              show_default=False)] = None,
) -> None:
    """Serve a generator so others sample it with --generator remote:http://HOST:PORT.

    Example: [bold]tacodata serve vtdit:ckpt/vtdit --port 8765[/bold]
    """
    from rich.console import Console

    from tacodata.backends import Generator, resolve
    from tacodata.backends.remote import make_server

    gen = resolve(spec, Generator)
    server = make_server(gen, host, port, token)
    h, p = server.server_address[:2]
    Console(stderr=True).print(f"serving {spec} on http://{h}:{p} (Ctrl-C to stop)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        server.close_generator()


def register(app: typer.Typer) -> None:
    app.command()(serve)
