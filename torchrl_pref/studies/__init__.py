"""Tooling of the package's own studies (reward recovery, behaviours, distractors).

Not needed to run PEBBLE: the episode cache of the offline studies, the aggregation of
their results (rliable), scripted behaviours and their random search, and the
distractor textures. Reached as ``torchrl_pref.studies``; ``import torchrl_pref``
does not load it.
"""

from torchrl_pref.studies.episode_cache import EpisodeCache, episode_record

__all__ = ["EpisodeCache", "episode_record"]
