"""How croptrail's stores are kept, apart from what they hold (the contract is the rest of ``data_schema``): atomic
outputs with their locks, markers and crash recovery (:mod:`.atomic`), where a store lives, local or object storage
(:mod:`.location`, :mod:`.remote`), and the integrity of stored chunks (:mod:`.verify`)."""
