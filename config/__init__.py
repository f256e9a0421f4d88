"""The default cell and its files, installed as the package data `gateway.defaults` (see
gateway/config/data.py)."""
