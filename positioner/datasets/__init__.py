"""Message schemas and codecs, MCAP writer and fast reader, recovery, DataFrames."""
