"""The papers' tables and figures as reproducible experiments (one module per experiment)."""
