"""Constants shared by the campaign modules: the confidence, the file layout, the episode type."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from bayesmpc import CONFIDENCE as CONFIDENCE

CAMPAIGN_DIR = "campaign"
RUNS_FILE = "runs.jsonl"
SUMMARY_FILE = "campaign.json"

EpisodeFn = Callable[[str, dict[str, Any], dict[str, Any], int, int], dict[str, Any]]
"""``(controller, models, config_dict, seed, run) -> JSON-ready result dict``."""
