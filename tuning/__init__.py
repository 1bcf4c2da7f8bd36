"""tuning: gradient-based auto-tuning of pneujax controllers through the RMSE (5.7)."""

__all__: list[str] = []
