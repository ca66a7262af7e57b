"""How stages and clients reach each other: the XSUB/XPUB bus and its framing
(`bus`), endpoint names and the runtime directory (`endpoints`), CURVE keys
(`curve`). Below the runtimes, above the stages; no stage imports it."""
