"""`sim-bridge campaign`: fly every (model, noise level, seed, trial) of a campaign and write a results folder.

The default config (missions/campaign.toml) is the paper's protocol: M0-M4, levels 1 and 2, 6 seeds, 3 trials
per track, at most 32 gates, a trial ends at the first miss or crash. Modes (``[campaign] mode`` or
``--mode``): "inprocess" (``experiments.inprocess``: world, autopilot and pipeline in one process, no Zenoh
or MAVLink) and "sitl" (the real processes in lockstep, on a mission made for the trial). Both fly the same
trial alike (tests/integration/test_campaign_sitl.py): the in-process flight arms on its first frame, as
the companion does.

One module per job: ``config`` (the campaign file and command-line overrides), ``trial`` (one in-process
trial and its trials.csv row), ``sitl`` (one trial by the real processes), ``runner`` (the results folder,
resume, pool), ``report`` (results.md, gates.png, top views), ``cli`` (the command).
"""
from experiments.campaign.cli import add_arguments, main, run
from experiments.campaign.config import (
                                         LEVELS,
                                         MODES,
                                         PILOTS,
                                         UNTRAINED,
                                         CampaignConfig,
                                         check_models,
                                         config_from_args,
                                         load_campaign,
)
from experiments.campaign.report import find_ece, gates_png, results_markdown, summarize, write_results
from experiments.campaign.runner import FolderLock, read_trials, run_campaign, trial_keys, workers_for
from experiments.campaign.sitl import check_sitl, fly_trial_sitl, sitl_workdir, trial_mission
from experiments.campaign.trial import (
                                         CSV_FIELDS,
                                         detection,
                                         fly_trial_inprocess,
                                         navigation_model,
                                         run_trial,
                                         trial_pilot,
                                         trial_track,
)

__all__ = ["CSV_FIELDS", "LEVELS", "MODES", "PILOTS", "UNTRAINED", "CampaignConfig", "FolderLock", "add_arguments",
           "check_models", "check_sitl", "config_from_args", "detection", "find_ece", "fly_trial_inprocess", "fly_trial_sitl",
           "gates_png", "load_campaign", "main", "navigation_model", "read_trials", "results_markdown", "run",
           "run_campaign", "run_trial", "sitl_workdir", "summarize", "trial_keys", "trial_mission", "trial_pilot",
           "trial_track", "workers_for", "write_results"]
