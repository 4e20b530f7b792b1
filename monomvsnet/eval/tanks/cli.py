"""``python -m monomvsnet.eval.tanks {package,evaluate}``: see :mod:`monomvsnet.eval.tanks`."""

from __future__ import annotations

import argparse
import logging

from ...utils.errors import run_cli
from .evaluate import ICP_CRITERIA, evaluate_scene
from .submission import SPLITS, package_submission

logger = logging.getLogger(__name__)


DESCRIPTION = (
    "Tanks and Temples: leaderboard submission packager and offline evaluator for the training scenes."
)


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.eval.tanks``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.eval.tanks")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m monomvsnet.eval.tanks", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    pack = sub.add_parser("package", help="assemble a leaderboard submission folder")
    pack.add_argument("--input", required=True, help="folder with <Scene>.ply (and <Scene>.log)")
    pack.add_argument("--split", required=True, choices=SPLITS)
    pack.add_argument("--out", required=True, help="submission folder to write")
    pack.add_argument("--logs", default=None, help="folder with the <Scene>.log files (default: --input)")
    ev = sub.add_parser("evaluate", help="score a reconstruction of a training scene")
    ev.add_argument("--ply", required=True)
    ev.add_argument("--gt-dir", required=True, help="folder with <Scene>.ply, .json, _trans.txt, ...")
    ev.add_argument("--scene", required=True)
    ev.add_argument("--log", default=None, help="trajectory of the reconstruction (default: reference frame)")
    ev.add_argument("--tau", type=float, default=None, help="threshold (default: the scene's)")
    ev.add_argument("--out-dir", default=None, help="write coloured error clouds, histograms and a json")
    ev.add_argument("--icp", default="toolbox", choices=ICP_CRITERIA, help="ICP stopping rule (see the docs)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    if args.command == "package":
        for path in package_submission(args.input, args.split, args.out, args.logs):
            logger.info("  %s", path)
    else:
        r = evaluate_scene(args.ply, args.gt_dir, args.scene, args.log, args.tau, args.out_dir, args.icp)
        logger.info(
            "%s (tau %.4g): precision %.2f %%, recall %.2f %%, F-score %.2f %%",
            r["scene"],
            r["tau"],
            100 * r["precision"],
            100 * r["recall"],
            100 * r["fscore"],
        )
    return 0
