"""The PLC interface over Modbus TCP: the register map as data (:mod:`.registers`),
the result queue and its handshake (:mod:`.handshake`), the register image
(:mod:`.image`), server mode (:mod:`.server`), client mode (:mod:`.client`), the sink
(:mod:`.sink`) and the commissioning tool that plays the PLC (:mod:`.plc`).
``docs/registers.md`` is written from :mod:`.registers`."""
