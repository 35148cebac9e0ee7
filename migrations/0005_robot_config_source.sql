-- What the configuration file said about each robot at the last start (JSON: geometry,
-- calibration, devices; a key is absent when the file did not give it). A start compares the file
-- with it: a value the file changed since then is the deployer's newest word and is used; a value
-- it did not change leaves in place what an admin stored since (PUT /api/robots/{id}).
ALTER TABLE robots ADD COLUMN config_file TEXT CHECK (config_file IS NULL OR json_valid(config_file));
