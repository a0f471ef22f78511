# The paper's agent-wise filter: keep an instance if both hold.
name: score_distance
score_threshold: 0.5     # tau: max class score
max_distance_m: 20.5     # mu: closest-point distance to the agent
