"""The shipped manifests, installed as package data of ``aosim.manifests`` (see aosim/compose/catalogue.py)."""
