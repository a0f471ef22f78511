# Keep instances with max class score >= tau, for every agent alike.
name: score
score_threshold: 0.5     # tau
