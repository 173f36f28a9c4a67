"""``python -m toy_cli ...``: the softrom CLI on the toy stages (``TOY_GRAPH=NOISY`` for the
graph with a non-reproducible stage)."""

import os

import toy_stages
from softrom.pipeline.cli import main
from softrom.pipeline.graph import Graph

if __name__ == "__main__":
    main(obj={"graph": Graph(getattr(toy_stages, os.environ.get("TOY_GRAPH", "STAGES")))})
