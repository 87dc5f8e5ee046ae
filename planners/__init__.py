"""Planners: policies that search the lake itself (no network); ``planners.baselines`` holds them."""
