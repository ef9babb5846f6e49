"""limloc view [DATASET] [--map MAPDIR]: the web viewer (viser), on the demo scene by default."""

from __future__ import annotations

import logging


def register(sub) -> None:
    p = sub.add_parser("view", help="serve the web viewer on a dataset (default: the embedded demo scene)")
    p.add_argument("dataset", nargs="?", default=None, help="dataset directory (default: assets/demo_scene)")
    p.add_argument("--map", dest="map_dir", default=None, help="map directory for localization (else built and cached)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-points", type=int, default=300_000, help="display budget of cloud points")
    p.add_argument("--cache-dir", default=None, help="where built maps are cached (default ~/.cache/limloc/viewer)")
    p.set_defaults(func=run)


def run(args) -> int:
    import limloc_viewer  # viser loads only for this command

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    app = limloc_viewer.serve(args.dataset, map_dir=args.map_dir, host=args.host, port=args.port, block=False,
                              max_points=args.max_points, cache_dir=args.cache_dir)
    print(f"viewer: open {app.url} (Ctrl-C to stop)", flush=True)
    try:
        import threading

        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
