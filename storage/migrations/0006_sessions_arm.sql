-- Issue 18: the arm a session's robot was (shared.robot.arms: pa10, panda, xarm7, ur5, jaco, so101).
-- Indexed from the file's session record (`arm`: what the robot announced on robot/info, else the
-- `arm` of the SESSION_START detail); empty there (no robot announced one): NULL.  A file from before
-- issue 18 has no `arm` key: the PA-10 was then the only arm neurogaze simulated, so a file holding
-- joint states is a PA-10's ('pa10') and one without any has no arm (NULL).
-- The rows indexed before this migration get what the catalog itself knows: the SESSION_START
-- detail's `arm`, else 'pa10' where the file held joint states; `neurogaze lake index --rebuild`
-- reads each file's own record again.
ALTER TABLE recordings ADD COLUMN arm VARCHAR;
ALTER TABLE sessions ADD COLUMN arm VARCHAR;
UPDATE recordings SET arm = coalesce(
    json_extract_string(session_config, '$.arm'),
    CASE WHEN path IN (SELECT path FROM streams WHERE topic = '/robot/joint_state' AND messages > 0) THEN 'pa10' END);
UPDATE sessions SET arm = (SELECT max(r.arm) FROM recordings r WHERE r.session_id = sessions.session_id);
