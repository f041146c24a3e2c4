#!/bin/bash
# A single-node Slurm cluster on this machine, to try `subretinal campaign --slurm` without a
# real cluster: munged, slurmctld and slurmd on localhost (ports 26817/26818) with the slurm.conf
# that tests/slurm.rs writes (select/cons_tres on the node's cores, proctrack/linuxproc, task/none,
# no accounting), all state under DIR. The daemons run at nice 10, so their jobs yield to
# interactive work. Needs Debian's slurm-wlm and munge, and root (SlurmUser=root).
#   scripts/slurm-single-node.sh /tmp/cluster
#   export SLURM_CONF=/tmp/cluster/slurm.conf
#   subretinal campaign --campaign specs/campaigns/image_standard.toml --slurm --tasks 2 --out /tmp/cluster/image_standard
#   kill $(cat /tmp/cluster/*.bgpid)        # stop it
set -euo pipefail
D=${1:?usage: scripts/slurm-single-node.sh DIR (an empty folder for the cluster state)}
mkdir -p "$D"; D=$(cd "$D" && pwd)
cd $D
mkdir -p state spool log
[ -f munge.key ] || { dd if=/dev/urandom of=munge.key bs=1024 count=1 2>/dev/null; chmod 400 munge.key; }
NODE=$(slurmd -C | grep ^NodeName= | sed 's/^NodeName=[^ ]* //; s/ UpTime=.*//')
cat > slurm.conf <<CONF
ClusterName=subretinal-bench
SlurmctldHost=localhost
SlurmctldPort=26817
SlurmdPort=26818
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$D/munge.socket
StateSaveLocation=$D/state
SlurmdSpoolDir=$D/spool
SlurmctldPidFile=$D/slurmctld.pid
SlurmdPidFile=$D/slurmd.pid
SlurmctldLogFile=$D/log/slurmctld.log
SlurmdLogFile=$D/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
ReturnToService=2
SlurmdParameters=config_overrides
MinJobAge=3600
NodeName=localhost $NODE NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
setsid nice -n 10 munged -F -f --socket=$D/munge.socket --key-file=$D/munge.key --pid-file=$D/munged.pid --log-file=$D/log/munged.log --seed-file=$D/munged.seed > log/munged.out 2>&1 < /dev/null &
echo $! > munged.bgpid
sleep 1
export SLURM_CONF=$D/slurm.conf
setsid nice -n 10 slurmctld -D -c -f $D/slurm.conf > log/ctld.out 2>&1 < /dev/null & echo $! > ctld.bgpid
setsid nice -n 10 slurmd -D -N localhost -f $D/slurm.conf > log/d.out 2>&1 < /dev/null & echo $! > d.bgpid
for i in $(seq 40); do sinfo -h -o %t 2>/dev/null | grep -q idle && break; sleep 0.5; done
sinfo
