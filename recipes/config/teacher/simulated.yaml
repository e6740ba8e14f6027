# The simulated teacher: labels from the environment's true reward (B-Pref presets).
kind: simulated
preset: oracle               # oracle | mistake | noisy | skip | myopic | equal | goal
equal_threshold: null        # a fixed |R0 - R1| below which the teacher answers "equal" (null: the preset's)
