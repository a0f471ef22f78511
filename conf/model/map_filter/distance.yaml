# Keep instances whose closest point is within mu of the agent.
name: distance
max_distance_m: 20.5     # mu
