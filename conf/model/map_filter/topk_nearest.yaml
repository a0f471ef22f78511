# Keep the k instances nearest to each agent (closest-point distance).
name: topk_nearest
k: 16                   # instances kept per agent
