"""Baselines the paper compares against, re-implemented here (torch): INR-DOM (``inr_dom``)."""
