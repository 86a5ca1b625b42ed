"""One module per job, each with a LightningModule (where it trains) and a pure ``run(cfg) -> dict``."""
