"""limloc view [DATASET] [--map MAPDIR]: the web viewer (viser), on the demo scene by default."""

from __future__ import annotations

import logging

from ..tiled import CLOUD_ACCESS, TILED_MIN_POINTS


def register(sub) -> None:
    p = sub.add_parser("view", help="serve the web viewer on a dataset (default: the embedded demo scene)")
    p.add_argument("dataset", nargs="?", default=None, help="dataset directory (default: assets/demo_scene)")
    p.add_argument("--map", dest="map_dir", default=None,
                   help="map directory: shown as built (its stats.json config and numbers) and used for "
                        "localization; without it the viewer uses build-map's defaults and builds a map on "
                        "first Localize (cached)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-points", type=int, default=20_000,
                   help="display budget of cloud points (default 20,000: keeps a software-WebGL browser at "
                        "interactive frame rates; a GPU browser takes millions)")
    p.add_argument("--max-frustum-points", type=int, default=10_000,
                   help="display budget of the selected reference's frustum points (visible / removed; "
                        "default 10,000)")
    p.add_argument("--max-thumbnails", type=int, default=40,
                   help="draw photos on the reference frustums when there are at most this many references "
                        "(default 40: each costs a software-WebGL browser about 3 ms per frame)")
    p.add_argument("--qa", dest="qa_dir", default=None,
                   help="limloc qa output of the map (with --map): frustums coloured by each reference's score, "
                        "the worst references listed, the selected one's residual arrows on its photo")
    p.add_argument("--cloud-access", choices=CLOUD_ACCESS, default="auto",
                   help="a tile store dataset: read by frustum per reference as build-map does (tiles), or whole "
                        f"(memory); auto: tiles from {TILED_MIN_POINTS:,} points on. Read by tiles, the scene draws "
                        "a per-tile sample of the store")
    p.add_argument("--cache-dir", default=None, help="where built maps are cached (default ~/.cache/limloc/viewer)")
    p.set_defaults(func=run)


def serve_viewer(dataset, map_dir=None, host: str = "127.0.0.1", port: int = 8080, block: bool = True, **kwargs):
    """Start the web viewer (limloc_viewer.serve). The one place where limloc imports the viewer
    package, lazily: limloc itself never depends on it, and viser loads only when a viewer starts."""
    import limloc_viewer

    return limloc_viewer.serve(dataset, map_dir=map_dir, host=host, port=port, block=block, **kwargs)


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    app = serve_viewer(args.dataset, map_dir=args.map_dir, host=args.host, port=args.port, block=False,
                       max_points=args.max_points, max_frustum_points=args.max_frustum_points,
                       max_thumbnails=args.max_thumbnails, qa_dir=args.qa_dir,
                       cache_dir=args.cache_dir, cloud_access=args.cloud_access)
    print(f"viewer: open {app.url} (Ctrl-C to stop)", flush=True)
    try:
        import threading

        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
