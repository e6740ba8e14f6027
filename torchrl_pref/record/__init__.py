"""Recording: query clips and rollout videos."""
