"""Data: the sample schema, dataset shards, nuScenes/OmniDrive loader, bag <-> episode."""
