"""isreplay: importance-sampling policy evaluation and improvement (Shelton 2001)."""
