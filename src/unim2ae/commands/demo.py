"""``unim2ae demo``: build a small synthetic dataset, pre-train the tiny preset, write pictures."""

HELP = "build demo data, pre-train the tiny preset on CPU and write reconstructions (not available yet)"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="runs/demo", help="run directory")


def run(args) -> int:
    print("unim2ae demo: not available yet (needs the pre-training loop, issue #7).")
    return 0
