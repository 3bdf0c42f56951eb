"""The estimators of the paper (Secs. 2-3): policy, returns, AIW, IWCV."""
