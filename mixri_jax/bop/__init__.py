"""The BOP19 protocol: result csv files, pose errors (MSSD, MSPD, VSD), matching and recall, the scorer CLI."""
