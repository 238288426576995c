"""Converters of the authors' CARLA data (CoRL2017 HDF5, CARLA100 episodes) into CIL datasets."""
