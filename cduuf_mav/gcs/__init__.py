"""The ground station: snapshot building and stale rules (:mod:`.snapshot`), touchdown detection
(:mod:`.touchdown`), Zenoh publishing (:mod:`.publish`) and the control loop (:mod:`.station`)."""
