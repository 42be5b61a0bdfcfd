"""The motion database (§3): simulations, traced trajectories, segments, SVD, trees."""
