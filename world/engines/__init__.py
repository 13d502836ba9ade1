"""The engines that run agents as processes over Zenoh: lockstep and real time
(docs/architecture.md "Processes")."""
