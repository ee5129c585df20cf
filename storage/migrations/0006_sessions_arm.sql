-- Issue 18: the arm a session's robot was (shared.robot.arms: pa10, panda, xarm7, ur5, jaco, so101).
-- From the file's session record (`arm`: what the robot announced on robot/info).  A file from
-- before issue 18 has no `arm` key: the PA-10 was then the only arm neurogaze simulated, so a file
-- holding joint states is a PA-10's ('pa10') and one without any robot stream has no arm (NULL).
-- A new file whose robot announced nothing has an empty `arm`: NULL too.  The rows indexed before
-- this migration get the same rule here as re-indexing them would.
ALTER TABLE recordings ADD COLUMN arm VARCHAR;
ALTER TABLE sessions ADD COLUMN arm VARCHAR;
UPDATE recordings SET arm = 'pa10'
    WHERE path IN (SELECT path FROM streams WHERE topic = '/robot/joint_state' AND messages > 0);
UPDATE sessions SET arm = 'pa10'
    WHERE session_id IN (SELECT session_id FROM recordings WHERE arm = 'pa10');
