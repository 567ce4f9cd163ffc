"""The operator view (`pickcell operator`): a web page for the cell, served beside it as a Zenoh
client of the cell router. Modules: `cache` (the cell's state, fed by Zenoh subscriptions),
`alarms` and `stats` (pure logic), `hub` (server-sent event fan-out), `auth` (the bearer token),
`actions` (queries to the robot agent), `app` (the HTTP app), `server` (the command); the page
itself is plain HTML/CSS/JS in `static/`."""
