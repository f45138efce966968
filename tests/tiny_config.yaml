# Workflow settings for the tiny CI scene: a short inversion (the defaults run up to 12 outer
# iterations; three are enough to check the wiring and that the fit improves).
inverse:
  max_iterations: 3
  irls_iterations: 2
