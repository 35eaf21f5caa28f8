"""The tasks and their functional env (gymnax style), wrappers, rollouts, the gymnasium front
ends and NumPy drawing of a world. Built on `sim` only."""
