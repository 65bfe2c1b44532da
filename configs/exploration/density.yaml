# a count-based bonus for sparse rewards: scale / sqrt(1 + n(y)), n the pseudo-count of visits
# near y from the kernel density of a uniform sample of the visited states (training only)
name: density
