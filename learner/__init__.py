"""TD-MPC learner."""
