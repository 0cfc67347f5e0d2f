"""Airframe TOML files shipped as package data (`default.toml` is the formation paper's quadrotor)."""
