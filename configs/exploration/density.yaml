# a count-based bonus for sparse rewards: scale / sqrt(1 + n(y)), n the pseudo-count of visits
# near y from the kernel density of a uniform sample of the visited states (training only)
name: density
scale: 0.1          # the bonus per step of a state never visited, in the env's reward units
memory: 2048        # visited states kept
lengthscale: null   # the density kernel's (null: the policy's)
