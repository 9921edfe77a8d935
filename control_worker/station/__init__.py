"""A station of one to three boxes loading one specimen: its document, its frame, its shared block."""
