"""Collection: the collector over controllers, demo following, learning rewards, workers."""
