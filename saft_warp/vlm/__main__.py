"""Command line of the reward models: fetch open_clip weights into the local cache (needs the network).

    python -m saft_warp.vlm download ViT-B-16 laion2b_s34b_b88k
"""

from __future__ import annotations

import sys

from saft_warp.settings import OneLineParser
from saft_warp.vlm.openclip import download_weights


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m saft_warp.vlm",
                           description="Fetch open_clip weights into the local cache (needs the network).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    fetch = sub.add_parser("download", help="download ARCH's pretrained TAG")
    fetch.add_argument("architecture")
    fetch.add_argument("tag")
    fetch.add_argument("--cache-dir", default=None)
    args = parser.parse_args(argv)
    try:
        print(download_weights(args.architecture, args.tag, args.cache_dir))
    except ValueError as err:
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
