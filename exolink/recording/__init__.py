"""The recording format the stack writes and reads: MCAP schemas, reading back."""
