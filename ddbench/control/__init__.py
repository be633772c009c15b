"""Position controllers: sliding family (AC, SMC, RC) over any residual model, PID; L1 in baselines."""
